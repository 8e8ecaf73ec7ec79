"""2-D EKF-SLAM for teaching: a robot (x, y, theta) with odometry (v, omega) controls and range-bearing
measurements of point landmarks with known identities, driven once around a loop; the pictures of the lectures
(uncertainty ellipses growing while exploring and shrinking at loop closure; the full covariance as an image).

    python -m vslam.filter.ekf2d --out docs/ekf2d      # simulate, filter, write the three PNGs and print figures

State [x, y, theta, l1x, l1y, ...] (metres, radians); the update is the same Joseph form as the 3-D filter's.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vslam.filter.joseph import joseph_update


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class LoopWorld:
    """A simulated run: true poses (N, 3) [x, y, theta], landmarks (L, 2), noisy controls (N-1, 2) [v m/step,
    omega rad/step], per step the observed landmark ids and their noisy [range m, bearing rad]."""

    poses: np.ndarray
    landmarks: np.ndarray
    controls: np.ndarray
    observations: list[tuple[np.ndarray, np.ndarray]]
    sigma_v: float
    sigma_w: float
    sigma_r: float
    sigma_b: float


def simulate_loop(n: int = 200, radius: float = 10.0, n_landmarks: int = 80, sensor_range: float = 4.0,
                  sigma_v: float = 0.02, sigma_w: float = np.radians(0.6), sigma_r: float = 0.1,
                  sigma_b: float = np.radians(2.0), seed: int = 0) -> LoopWorld:
    """One lap of a circle of `radius` m in n steps through landmarks scattered around it, seen within
    sensor_range m (ahead, +-90 deg), with Gaussian control and measurement noise of the given sigmas."""
    rng = np.random.default_rng(seed)
    step = 2 * np.pi / n
    v, w = radius * step, step
    poses = np.zeros((n + 1, 3))
    for k in range(n):
        x, y, th = poses[k]
        poses[k + 1] = [x + v * np.cos(th + w / 2), y + v * np.sin(th + w / 2), wrap(th + w)]
    a = rng.uniform(0, 2 * np.pi, n_landmarks)
    r = radius + rng.uniform(-3.0, 3.0, n_landmarks)
    lm = np.column_stack([r * np.sin(a), radius - r * np.cos(a)])
    controls = np.column_stack([v + rng.normal(0, sigma_v, n), w + rng.normal(0, sigma_w, n)])
    obs = []
    for k in range(n + 1):
        d = lm - poses[k, :2]
        rng_k = np.hypot(d[:, 0], d[:, 1])
        bear = wrap(np.arctan2(d[:, 1], d[:, 0]) - poses[k, 2])
        vis = np.flatnonzero((rng_k < sensor_range) & (np.abs(bear) < np.pi / 2))
        z = np.column_stack([rng_k[vis] + rng.normal(0, sigma_r, len(vis)),
                             wrap(bear[vis] + rng.normal(0, sigma_b, len(vis)))])
        obs.append((vis, z))
    return LoopWorld(poses, lm, controls, obs, sigma_v, sigma_w, sigma_r, sigma_b)


@dataclass
class Ekf2d:
    """2-D EKF-SLAM: mean x (3 + 2L,) and covariance P; landmarks enter on their first sighting."""

    sigma_v: float
    sigma_w: float
    sigma_r: float
    sigma_b: float
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))
    P: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    slot: dict[int, int] = field(default_factory=dict)

    def predict(self, u: np.ndarray) -> None:
        """Odometry step u = [v (m), omega (rad)] along the arc's chord; landmarks stay."""
        v, w = u
        x, y, th = self.x[:3]
        c, s = np.cos(th + w / 2), np.sin(th + w / 2)
        self.x[:3] = [x + v * c, y + v * s, wrap(th + w)]
        F = np.array([[1, 0, -v * s], [0, 1, v * c], [0, 0, 1]])
        G = np.array([[c, -v * s / 2], [s, v * c / 2], [0, 1]])
        Q = G @ np.diag([self.sigma_v ** 2, self.sigma_w ** 2]) @ G.T
        self.P[:3, :] = F @ self.P[:3, :]
        self.P[:, :3] = self.P[:, :3] @ F.T
        self.P[:3, :3] += Q

    def update(self, ids: np.ndarray, z: np.ndarray) -> float:
        """Range-bearing measurements z (M, 2) of landmarks `ids`: known ones in one Joseph update, new ones
        initialised (with their correlation to the pose); returns the update's NIS (0 without one)."""
        Rz = np.diag([self.sigma_r ** 2, self.sigma_b ** 2])
        known = [k for k, i in enumerate(ids) if int(i) in self.slot]
        nis = 0.0
        if known:
            m = len(known)
            slots = np.array([self.slot[int(ids[k])] for k in known])
            cols = np.r_[0, 1, 2, (3 + 2 * slots[:, None] + np.arange(2)).ravel()]
            H = np.zeros((2 * m, 3 + 2 * m))
            nu = np.zeros(2 * m)
            for j, (k, s) in enumerate(zip(known, slots)):
                d = self.x[3 + 2 * s: 5 + 2 * s] - self.x[:2]
                q = d @ d
                r = np.sqrt(q)
                nu[2 * j: 2 * j + 2] = [z[k, 0] - r, wrap(z[k, 1] - (np.arctan2(d[1], d[0]) - self.x[2]))]
                Hr = np.array([[-d[0] / r, -d[1] / r, 0], [d[1] / q, -d[0] / q, -1]])
                H[2 * j: 2 * j + 2, :3] = Hr
                H[2 * j: 2 * j + 2, 3 + 2 * j: 5 + 2 * j] = -Hr[:, :2]
            R = np.kron(np.eye(m), Rz)
            self.P, dx, nis = joseph_update(self.P, cols, H, R, nu)
            self.x = self.x + dx
            self.x[2] = wrap(self.x[2])
        for k, i in enumerate(ids):
            if int(i) in self.slot:
                continue
            r, b = z[k]
            th = self.x[2] + b
            l = self.x[:2] + r * np.array([np.cos(th), np.sin(th)])
            Jx = np.array([[1, 0, -r * np.sin(th)], [0, 1, r * np.cos(th)]])
            Jz = np.array([[np.cos(th), -r * np.sin(th)], [np.sin(th), r * np.cos(th)]])
            n = len(self.x)
            P = np.zeros((n + 2, n + 2))
            P[:n, :n] = self.P
            P[n:, :n] = Jx @ self.P[:3, :]
            P[:n, n:] = P[n:, :n].T
            P[n:, n:] = Jx @ self.P[:3, :3] @ Jx.T + Jz @ Rz @ Jz.T
            self.P = P
            self.x = np.r_[self.x, l]
            self.slot[int(i)] = (n - 3) // 2
        return nis


@dataclass
class Run2d:
    """What the 2-D filter produced: estimated poses (N, 3), pose covariances (N, 3, 3), the final state and
    covariance, and the slot order of the landmarks."""

    poses: np.ndarray
    covariances: np.ndarray
    x: np.ndarray
    P: np.ndarray
    slot: dict[int, int]


def run_filter(world: LoopWorld) -> Run2d:
    """Filter the simulated run from the true first pose (known exactly: it defines the world)."""
    f = Ekf2d(world.sigma_v, world.sigma_w, world.sigma_r, world.sigma_b)
    f.x[:3] = world.poses[0]
    poses, covs = [], []
    for k in range(len(world.poses)):
        if k:
            f.predict(world.controls[k - 1])
        f.update(*world.observations[k])
        poses.append(f.x[:3].copy())
        covs.append(f.P[:3, :3].copy())
    return Run2d(np.array(poses), np.array(covs), f.x, f.P, f.slot)


def position_sigma(covariances: np.ndarray) -> np.ndarray:
    """sqrt(trace) of the position block (N,) m: one number for the robot's position uncertainty."""
    return np.sqrt(covariances[:, 0, 0] + covariances[:, 1, 1])


def _ellipse(ax, mean: np.ndarray, C: np.ndarray, color: str, lw: float = 1.0, label: str | None = None) -> None:
    """3-sigma ellipse of 2x2 covariance C around mean."""
    from matplotlib.patches import Ellipse

    w, V = np.linalg.eigh(C)
    ax.add_patch(Ellipse(tuple(mean), 6 * np.sqrt(max(w[1], 0)), 6 * np.sqrt(max(w[0], 0)),
                         angle=np.degrees(np.arctan2(V[1, 1], V[0, 1])), fill=False, color=color, lw=lw,
                         label=label))


def write_pictures(world: LoopWorld, run: Run2d, out: Path) -> dict[str, Path]:
    """ekf2d_ellipses.png (paths, 3-sigma robot ellipses along the lap, landmark ellipses at the end),
    ekf2d_sigma.png (position uncertainty over the lap) and ekf2d_covariance.png (final |correlation| matrix)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    n = len(run.poses)
    closure = loop_closure_step(world, run)
    fig, ax = plt.subplots(figsize=(6.2, 6.0))
    ax.plot(world.poses[:, 0], world.poses[:, 1], "--", color="0.5", lw=1, label="true path")
    ax.plot(run.poses[:, 0], run.poses[:, 1], color="tab:blue", lw=1.2, label="EKF estimate")
    ax.plot(world.landmarks[:, 0], world.landmarks[:, 1], "k+", ms=6, label="true landmarks")
    cmap = plt.get_cmap("viridis")
    for k in range(0, n, 8):
        _ellipse(ax, run.poses[k, :2], run.covariances[k, :2, :2], cmap(k / n), 1.0)
    _ellipse(ax, run.poses[closure - 1, :2], run.covariances[closure - 1, :2, :2], "tab:red", 2.0,
             f"robot before loop closure (step {closure - 1})")
    _ellipse(ax, run.poses[closure, :2], run.covariances[closure, :2, :2], "tab:green", 2.0,
             f"robot after (step {closure})")
    for i, s in run.slot.items():
        j = 3 + 2 * s
        _ellipse(ax, run.x[j:j + 2], run.P[j:j + 2, j:j + 2], "tab:orange", 0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("2-D EKF-SLAM, one lap: 3-sigma ellipses (colour = time)")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    paths["ellipses"] = out / "ekf2d_ellipses.png"
    fig.savefig(paths["ellipses"], dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.2, 2.8))
    ax.plot(position_sigma(run.covariances), color="tab:blue")
    ax.axvline(closure, color="tab:green", ls="--", label="loop closure (first landmark seen again)")
    ax.set_xlabel("step")
    ax.set_ylabel("position sigma (m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths["sigma"] = out / "ekf2d_sigma.png"
    fig.savefig(paths["sigma"], dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.4, 4.8))
    d = np.sqrt(np.diag(run.P))
    im = ax.imshow(np.abs(run.P / np.outer(d, d)), cmap="magma", vmin=0, vmax=1)
    fig.colorbar(im, ax=ax, label="|correlation|")
    ax.set_title("Full covariance after the lap: |correlation|\n(rows 0-2 robot, then landmarks in order of sighting)",
                 fontsize=9)
    fig.tight_layout()
    paths["covariance"] = out / "ekf2d_covariance.png"
    fig.savefig(paths["covariance"], dpi=80)
    plt.close(fig)
    for p in paths.values():
        _shrink_png(p)
    return paths


def _shrink_png(path: Path) -> None:
    """Re-save a PNG with a 64-colour palette (small enough to commit beside the README)."""
    from PIL import Image

    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=64)
    small.save(path, optimize=True)


def loop_closure_step(world: LoopWorld, run: Run2d) -> int:
    """The first step after the first half of the lap at which a landmark seen in the first 10 steps is seen again."""
    early = set(np.concatenate([world.observations[k][0] for k in range(10)]).tolist())
    for k in range(len(world.poses) // 2, len(world.poses)):
        if early & set(world.observations[k][0].tolist()):
            return k
    return len(world.poses) - 1


def main(argv: list[str] | None = None) -> int:
    """Simulate one lap, filter it, write the pictures and print the uncertainty before and after loop closure."""
    ap = argparse.ArgumentParser(prog="python -m vslam.filter.ekf2d", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/ekf2d", help="folder for the PNGs (default docs/ekf2d)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    world = simulate_loop(seed=args.seed)
    run = run_filter(world)
    paths = write_pictures(world, run, Path(args.out))
    k = loop_closure_step(world, run)
    s = position_sigma(run.covariances)
    err = np.hypot(*(run.poses[:, :2] - world.poses[:, :2]).T)
    print(f"loop closure at step {k}: position sigma {s[k - 1]:.3f} m -> {s[k]:.3f} m (max {s.max():.3f} m); "
          f"final position error {err[-1]:.3f} m, sigma {s[-1]:.3f} m; {len(run.slot)} landmarks")
    for p in paths.values():
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
