"""Back-end: pose graphs (SE(3)/SE(2)), g2o I/O, sparse Gauss-Newton/LM with robust kernels, chordal init, GNC.

Typical use (the pipeline's interface):
    graph = PoseGraph(dim=3)
    graph.add_node(0, T0, fixed=True); graph.add_node(1, T1)
    graph.add_edge(0, 1, Z_01, information_6x6, kind="odometry")   # information in [rotation, translation] order
    result = optimize(graph, solver="gn", kernel={"loop": Cauchy(1.0)})
    write_g2o("graph.g2o", result.to_graph(graph))
    graph, report = read_g2o_checked("in.g2o")  # validated: repairs listed in report.warnings
GTSAM is only imported by `vslam.backend.gtsam_backend`.
"""

from vslam.lazy_exports import lazy_exports

# Loaded on first use (vslam/lazy_exports.py): importing one submodule does not load the others.
__getattr__, __dir__ = lazy_exports(__name__, {
    "vslam.backend.chordal": ("chordal_initialization",),
    "vslam.backend.g2o_io": ("GraphWarning", "ReadReport", "read_g2o", "read_g2o_checked", "write_g2o"),
    "vslam.backend.gauss_newton": ("IterationLog", "OptimizationResult", "PoseGraphProblem", "graph_cost", "optimize"),
    "vslam.backend.gnc": ("GncResult", "gnc_optimize"),
    "vslam.backend.graph": ("EdgeArrays", "PoseGraph"),
    "vslam.backend.kernels": ("DCS", "Cauchy", "GemanMcClure", "Huber", "RobustKernel", "Tukey", "make_kernel"),
})

__all__ = [
    "PoseGraph",
    "EdgeArrays",
    "read_g2o",
    "read_g2o_checked",
    "ReadReport",
    "GraphWarning",
    "write_g2o",
    "optimize",
    "graph_cost",
    "OptimizationResult",
    "IterationLog",
    "PoseGraphProblem",
    "chordal_initialization",
    "gnc_optimize",
    "GncResult",
    "RobustKernel",
    "Huber",
    "Cauchy",
    "Tukey",
    "GemanMcClure",
    "DCS",
    "make_kernel",
]
