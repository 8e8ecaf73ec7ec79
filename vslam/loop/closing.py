"""Loop closing for the pipeline: keyframe pose graph, loop detection, robust Gauss-Newton, per-frame corrections.

The front-end keeps tracking in its own odometry frame. This stage keeps, per keyframe, a corrected pose T_w_kf
(the optimised pose-graph node), and maps any frame's odometry pose into the corrected world as
    T_w_f = T_w_kf_corrected · (T_w_kf_odo^-1 · T_w_f_odo),   kf = the frame's reference keyframe,
with T_w_kf_odo the keyframe's odometry pose when the frame was tracked. Keyframes not yet in an optimisation
are corrected by the correction C = T_w_kf_corrected · T_w_kf_odo^-1 of the newest optimised keyframe.

Odometry information scale (config loop.odometry_information_scale, default 0.1). Measured against ground truth
as the mean whitened squared error s = e^T Σ^-1 e (6 when calibrated) of the odometry chain over L keyframes,
Σ the chain covariance propagated from the per-edge information (scale 1):
  - sequences/sample (exact synthetic ground truth): per edge (L=1) 5.3; L=5, 10, 20, 40: 10.6, 11.1, 8.4, 3.8;
  - KITTI raw 0001 (OXTS ground truth): L=1 87; L=5, 10, 20, 40, 60: 41, 47, 78, 121, 137, i.e. a calibrated
    scale 6/s of 0.15 down to 0.044 (errors are correlated along the chain: neighbouring keyframes share points).
0.1 sits in KITTI's range; on the sample (where 1.0 is nearly calibrated) 1.0, 0.1 and 0.01 give the same APE
(0.053, 0.053, 0.055 m), so the softer odometry costs nothing there and keeps loop edges (whose information
the detector calibrated: measured/predicted variance ratio 0.55-1.21) from being outweighed on real drives.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from vslam.backend.graph import PoseGraph
from vslam.backend.kernels import make_kernel
from vslam.mapping.local_mapping import FrameResult, LocalMapping
from vslam.mapping.map import Keyframe, KeyframeLog
from vslam.geometry.camera import StereoCamera
from vslam.geometry.se3 import se3_inverse
from vslam.loop.detector import LoopConfig, LoopConstraint, LoopDetector
from vslam.loop.events import LoopEventParams, LoopEvents, loop_chi2


def odometry_graph(log: KeyframeLog, information_scale: float = 1.0) -> PoseGraph:
    """PoseGraph of the keyframes (first one fixed: the gauge) and their odometry edges, information (6x6,
    [rot, trans]) = symmetrised refinement Hessian x information_scale; poses are the front-end's T_w_kf."""
    graph = PoseGraph()
    for kf in log.keyframes:
        graph.add_node(kf.id, kf.pose, fixed=kf.id == 0)
    edges = log.odometry_edges()
    if edges:
        i, j, Z, info = zip(*edges)
        info = np.asarray(info)
        graph.add_edges(np.asarray(i), np.asarray(j), np.asarray(Z),
                        information_scale * 0.5 * (info + np.swapaxes(info, 1, 2)), kind="odometry")
    return graph


@dataclass
class LoopClosingStats:
    """Counts and timings of the loop-closing stage."""

    n_loops: int = 0  # verified loop constraints added to the graph
    n_accepted: int = 0  # loop edges whose final robust weight is >= accept_weight
    n_optimizations: int = 0
    n_events: int = 0  # groups of consistent loop detections accepted
    n_dropped: int = 0  # verified loops that consecutive keyframes did not confirm
    keyframe_ms: list[float] = field(default_factory=list)  # per keyframe: detection + optimisation time


class LoopClosing:
    """Keyframe pose graph with loop edges from LoopDetector, optimised by our Gauss-Newton once per loop event.

    Verified loops are accepted in events (LoopEvents: consecutive keyframes must agree), an event re-optimises
    only while its edges disagree with the estimate, and the optimisation runs in a background thread: it is
    submitted at keyframe k and its result applied at the next keyframe (waiting for it if needed), so results do
    not depend on timing."""

    def __init__(
        self, camera: StereoCamera, detector: LoopConfig, kernel: str = "dcs", kernel_width: float = 3.0,
        odometry_information_scale: float = 0.1, solver: str = "gn", max_iterations: int = 50,
        accept_weight: float = 0.5, events: LoopEventParams | None = None, background: bool = True,
        correct_map: bool = False,
    ) -> None:
        self.camera = camera
        self.detector = LoopDetector(detector, camera)
        self.kernel = make_kernel(kernel, kernel_width)
        self.information_scale = float(odometry_information_scale)
        self.solver = solver
        self.max_iterations = int(max_iterations)
        self.accept_weight = float(accept_weight)
        self.loops: list[LoopConstraint] = []
        self.corrected: dict[int, np.ndarray] = {}  # kf id -> optimised T_w_kf
        self._correction = np.eye(4)  # C of the newest optimised keyframe (world correction of the others)
        # Per frame: reference kf id, T_w_kf_odo when the frame was tracked, T_kf_odo^-1 T_f_odo.
        self._frames: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.stats = LoopClosingStats()
        self.events = LoopEvents(events)
        self._pool = ThreadPoolExecutor(max_workers=1) if background else None
        self._pending: tuple[Future, np.ndarray, list[int], PoseGraph] | None = None  # result, newest pose, ids, graph
        self._detection: tuple[int, Future] | None = None  # (keyframe id, its detection running in the pool)
        self.correct_map = bool(correct_map)
        self._hinted = 0  # loops whose older keyframes were handed to local mapping by a map correction

    # ------------------------------------------------------------------ per frame / keyframe
    def add_keyframe(self, kf: Keyframe, log: KeyframeLog, connected: np.ndarray | None = None) -> int:
        """Feed a new keyframe (features, stereo depths) to the detector, add its loop edges and re-optimise the
        graph when loops were found; keyframes in `connected` (sharing map points with it) are no loop candidates.
        With the background thread the keyframe's detection runs there and its loops are taken at the next call.
        Returns the number of loop edges accepted during this call."""
        t0 = time.perf_counter()
        self._collect()
        n_before = len(self.loops)
        self._collect_detection(log)
        uv = kf.features.uv
        pts_c = np.full((len(uv), 3), np.nan)
        ok = kf.stereo.valid & np.isfinite(kf.stereo.depth)
        pts_c[ok] = self.camera.backproject(uv[ok], kf.stereo.depth[ok])
        args = (kf.id, uv, kf.features.desc, pts_c, connected)
        if self._pool is None:
            self._accept(kf.id, self.detector.add_keyframe(*args), log)
        else:
            # Place recognition and verification of this keyframe run in the loop-closing thread while the next
            # frames are tracked; its loops are taken at the next keyframe (or the end), whatever the timing.
            self._detection = (kf.id, self._pool.submit(self.detector.add_keyframe, *args))
        self.stats.keyframe_ms.append((time.perf_counter() - t0) * 1e3)
        return len(self.loops) - n_before

    def _collect_detection(self, log: KeyframeLog) -> None:
        """Take the loops the previous keyframe's detection found (waiting for it if needed) into the events."""
        if self._detection is None:
            return
        kf_id, fut = self._detection
        self._detection = None
        self._accept(kf_id, fut.result(), log)

    def _accept(self, kf_id: int, found: list[LoopConstraint], log: KeyframeLog) -> None:
        """Verified loops of query keyframe kf_id through the events; re-optimise when an accepted one disagrees."""
        # The detector's flush (vocabulary learnt) returns the loops of many keyframes at once.
        new = self.events.push(kf_id, found) if all(c.j == kf_id for c in found) else self.events.push_many(found)
        self.loops.extend(new)
        if new and self._adds_information(new, log):
            self._submit(log)
        self._count_events()

    def _adds_information(self, new: list[LoopConstraint], log: KeyframeLog) -> bool:
        """Whether an accepted loop edge disagrees with the current estimate (whitened squared error above the
        event threshold): only then is re-optimising worth it."""
        poses = {c.i: self.keyframe_pose(c.i, log.keyframes[c.i].pose) for c in new}
        poses.update({c.j: self.keyframe_pose(c.j, log.keyframes[c.j].pose) for c in new})
        return bool(np.any(loop_chi2(new, poses) > self.events.params.reoptimize_chi2))

    def _count_events(self) -> None:
        self.stats.n_events = self.events.n_events
        self.stats.n_dropped = self.events.n_dropped

    def add_frame(self, ref: Keyframe, T_w_f_odo: np.ndarray) -> np.ndarray:
        """Record a frame tracked against reference keyframe `ref`; return its pose T_w_f in the corrected world."""
        rel = se3_inverse(ref.pose) @ T_w_f_odo
        self._frames.append((ref.id, ref.pose.copy(), rel))
        if not self.corrected:
            return T_w_f_odo.copy()  # no loop yet: exactly the odometry pose (no round-off either)
        return self.keyframe_pose(ref.id, ref.pose) @ rel

    def process(self, res: FrameResult, mapping: LocalMapping) -> np.ndarray:
        """One frame of the pipeline: its keyframe (if any) to the detector, keyframes sharing map points with it
        being no candidates; returns the frame's pose T_w_c in the corrected world, with the corrections known now."""
        pose = res.pose
        if res.is_keyframe:
            if self.correct_map and self._pending is not None:
                self._collect()
                pose = self._move_map(mapping, res.keyframe.id)[res.keyframe.id] @ pose
            self.add_keyframe(res.keyframe, mapping.log, mapping.connected_keyframes(res.keyframe))
        ref = res.keyframe if res.is_keyframe else mapping.reference_keyframe
        return self.add_frame(ref, pose)

    def _move_map(self, mapping: LocalMapping, reference_id: int) -> dict[int, np.ndarray]:
        """Local mapping takes the corrected world (correct_map): its keyframes move to their corrected poses;
        every frame recorded so far keeps its corrected pose, the corrections start again from identity.
        Returns C_k (4x4) per keyframe id."""
        hint = np.array([c.i for c in self.loops[self._hinted:]], np.int64)
        self._hinted = len(self.loops)
        moved = mapping.adopt_loop_correction(lambda kf: self.keyframe_pose(kf.id, kf.pose), reference_id, hint)
        self._frames = [(r, self.keyframe_pose(r, T), rel) for r, T, rel in self._frames]
        self.corrected = {}
        self._correction = np.eye(4)
        return moved

    def finish(self, log: KeyframeLog) -> int:
        """End of the sequence: flush the detector (short sequences), final optimisation when there are loops.
        Returns the number of loop edges the flush added."""
        self._collect()
        self._collect_detection(log)
        self._collect()
        new = self.events.push_many(self.detector.flush())
        self.loops.extend(new)
        self._count_events()
        if self.loops:
            self.optimize(log)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        return len(new)

    # ------------------------------------------------------------------ back-end
    def graph(self, log: KeyframeLog) -> PoseGraph:
        """The keyframe pose graph: odometry edges (scaled information), loop edges, current corrected poses."""
        g = odometry_graph(log, self.information_scale)
        if self.loops:
            g.add_edges(
                np.array([c.i for c in self.loops]), np.array([c.j for c in self.loops]),
                np.array([c.T_ij for c in self.loops]),
                np.array([0.5 * (c.information + c.information.T) for c in self.loops]), kind="loop",
            )
        g.set_poses(np.array([self.keyframe_pose(kf.id, kf.pose) for kf in log.keyframes]).reshape(-1, 4, 4))
        return g

    def optimize(self, log: KeyframeLog) -> None:
        """Optimise the keyframe graph (robust kernel on loop edges, first keyframe fixed) from the current
        corrected poses now; keep the result as the keyframes' corrected poses."""
        self._collect()
        g = self.graph(log)
        newest = log.keyframes[-1]
        self._apply(self._solve(g), newest.pose.copy(), [kf.id for kf in log.keyframes], g)

    def _submit(self, log: KeyframeLog) -> None:
        """Optimise the graph as it is now in the background (synchronously without a pool); applied by _collect."""
        g = self.graph(log)
        newest = log.keyframes[-1]
        ids = [kf.id for kf in log.keyframes]
        if self._pool is None:
            self._apply(self._solve(g), newest.pose.copy(), ids, g)
            return
        self._pending = (self._pool.submit(self._solve, g), newest.pose.copy(), ids, g)

    def _collect(self) -> None:
        """Apply the background optimisation's result, waiting for it if it is still running."""
        if self._pending is None:
            return
        fut, newest_pose, ids, g = self._pending
        self._pending = None
        self._apply(fut.result(), newest_pose, ids, g)

    def _solve(self, g: PoseGraph):
        """The robust optimisation of graph g (reads only g: safe in the background thread)."""
        # Imported at the first loop: the solvers' scipy.sparse is not loaded by runs that close none.
        from vslam.backend.gauss_newton import optimize

        kernels = {"odometry": None, "loop": self.kernel}
        res = optimize(g, solver=self.solver, kernel=kernels, max_iterations=self.max_iterations)
        if self.kernel is not None:
            # A redescending kernel started where a true loop's residual is large (the drift) barely weighs it
            # and stops in the local minimum "loop ignored". A second start from the plain least-squares solution
            # (every loop trusted) reaches the corrected one; the lower robust cost of the two wins, so a false
            # loop still ends up ignored.
            trusted = optimize(g, solver=self.solver, max_iterations=self.max_iterations)
            res_b = optimize(g, solver=self.solver, kernel=kernels, max_iterations=self.max_iterations,
                             initial_poses=trusted.poses)
            if res_b.final_cost < res.final_cost:
                res = res_b
        return res

    def _apply(self, res, newest_pose: np.ndarray, ids: list[int], g: PoseGraph) -> None:
        """Keep an optimisation's poses as the corrected keyframe poses (newest_pose: the newest keyframe's
        odometry pose when the graph was built, for the correction of the keyframes made since)."""
        for k, T in zip(ids, res.poses):
            self.corrected[k] = T
        self._correction = res.poses[-1] @ se3_inverse(newest_pose)
        self.stats.n_optimizations += 1
        self.stats.n_loops = len(self.loops)
        self.stats.n_accepted = int(np.sum(self.loop_weights(g.with_poses(res.poses)) >= self.accept_weight))

    def loop_weights(self, graph: PoseGraph) -> np.ndarray:
        """Final robust weight (E_loop,) of each loop edge at the graph's poses (1 = fully trusted)."""
        from vslam.backend.gauss_newton import PoseGraphProblem

        problem = PoseGraphProblem(graph, {"odometry": None, "loop": self.kernel})
        _, s = problem.squared_errors(graph.poses)
        s = s[problem.is_loop]
        return np.ones_like(s) if self.kernel is None else self.kernel.weight(s)

    def loop_report(self, log: KeyframeLog) -> list[dict]:
        """Per loop edge: keyframe ids i (older) and j, their frame indices, inliers, BoW score, final weight."""
        if not self.loops:
            return []
        frame = {kf.id: kf.frame_index for kf in log.keyframes}
        weights = self.loop_weights(self.graph(log))
        return [
            {"kf_i": c.i, "kf_j": c.j, "frame_i": frame[c.i], "frame_j": frame[c.j], "inliers": int(c.inliers),
             "score": round(float(c.score), 4), "weight": round(float(w), 4)}
            for c, w in zip(self.loops, weights)
        ]

    def keyframe_pose(self, kf_id: int, T_w_kf_odo: np.ndarray) -> np.ndarray:
        """Corrected T_w_kf: the optimised node when the keyframe has been optimised, else C · T_w_kf_odo."""
        T = self.corrected.get(kf_id)
        return T.copy() if T is not None else self._correction @ T_w_kf_odo

    # ------------------------------------------------------------------ outputs
    def frame_poses(self) -> np.ndarray:
        """Corrected poses T_w_f (N, 4, 4) of every frame added, from the current keyframe corrections."""
        if not self._frames:
            return np.zeros((0, 4, 4))
        base = np.array([self.keyframe_pose(r, T) for r, T, _ in self._frames])
        return base @ np.array([rel for _, _, rel in self._frames])
