"""`vslam batch`: every sequence x configuration of a plan as one job (`vslam run`'s own code, each into
OUT/<config>/<sequence>/), run on Dask distributed (a LocalCluster of one-thread worker processes, or any cluster by
its scheduler address), with each job isolated (an exception, a dead worker or a time-out is that row's status),
--resume, and a leaderboard (csv, md, one self-contained html page) that also evaluates peers' trajectories.

Composition layer: `plan` (PLAN.yaml into jobs), `job` (one job, run inside a worker), `engine` (the Dask side:
cluster, submission, progress, resume, Ctrl-C), `leaderboard` (rows from run folders, peers, the three files).
"""
