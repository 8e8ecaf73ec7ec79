"""Robust kernels as IRLS weights, with the width k in units of the whitened error r = sqrt(e^T Ω e).

Each kernel gives loss(s) and weight(s) of the squared whitened error s = r^2, normalised like GTSAM's
mEstimators: loss(s) ≈ s / 2 for small s, and weight = 2 d loss / d s, so that the IRLS normal equations
Σ w J^T Ω J d = -Σ w J^T Ω e minimise the robust cost Σ loss(s) locally. The total cost of a graph is Σ loss(s_ij),
which is GTSAM's graph.error for the same robust noise models (for DCS, see `DCS`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RobustKernel:
    """Base class: the plain quadratic loss s/2 (no robustness), width unused."""

    width: float = 1.0
    name = "none"

    def loss(self, s: np.ndarray) -> np.ndarray:
        """Robust cost of squared whitened errors s (E,)."""
        return 0.5 * s

    def weight(self, s: np.ndarray) -> np.ndarray:
        """IRLS weights (E,) in [0, 1] for squared whitened errors s (E,)."""
        return np.ones_like(s)


@dataclass(frozen=True)
class Huber(RobustKernel):
    """Huber: quadratic up to r = k, linear beyond."""

    width: float = 1.345
    name = "huber"

    def loss(self, s: np.ndarray) -> np.ndarray:
        k = self.width
        r = np.sqrt(s)
        return np.where(r <= k, 0.5 * s, k * r - 0.5 * k * k)

    def weight(self, s: np.ndarray) -> np.ndarray:
        r = np.sqrt(s)
        return np.where(r <= self.width, 1.0, self.width / np.maximum(r, 1e-300))


@dataclass(frozen=True)
class Cauchy(RobustKernel):
    """Cauchy (Lorentzian): k^2/2 log(1 + r^2/k^2)."""

    width: float = 1.0
    name = "cauchy"

    def loss(self, s: np.ndarray) -> np.ndarray:
        k2 = self.width**2
        return 0.5 * k2 * np.log1p(s / k2)

    def weight(self, s: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + s / self.width**2)


@dataclass(frozen=True)
class Tukey(RobustKernel):
    """Tukey biweight: redescending, zero weight beyond r = k."""

    width: float = 4.6851
    name = "tukey"

    def loss(self, s: np.ndarray) -> np.ndarray:
        k2 = self.width**2
        u = np.clip(1.0 - s / k2, 0.0, None)
        return k2 / 6.0 * (1.0 - u**3)

    def weight(self, s: np.ndarray) -> np.ndarray:
        u = np.clip(1.0 - s / self.width**2, 0.0, None)
        return u * u


@dataclass(frozen=True)
class GemanMcClure(RobustKernel):
    """Geman-McClure: k^2 r^2 / (2 (k^2 + r^2))."""

    width: float = 1.0
    name = "gm"

    def loss(self, s: np.ndarray) -> np.ndarray:
        k2 = self.width**2
        return 0.5 * k2 * s / (k2 + s)

    def weight(self, s: np.ndarray) -> np.ndarray:
        k2 = self.width**2
        return (k2 / (k2 + s)) ** 2


@dataclass(frozen=True)
class DCS(RobustKernel):
    """Dynamic Covariance Scaling (Agarwal et al., ICRA 2013) with Φ = k^2: weight min(1, 2Φ/(Φ + r^2))^2.

    The loss is the integral of the weight (s/2 up to s = Φ, then 3Φ/2 - 2Φ^2/(Φ + s)), so the reported cost is
    the function IRLS actually minimises. GTSAM's DCS(c) takes c = Φ in squared units: use width k = sqrt(c).
    """

    width: float = 1.0
    name = "dcs"

    def loss(self, s: np.ndarray) -> np.ndarray:
        phi = self.width**2
        return np.where(s <= phi, 0.5 * s, 1.5 * phi - 2.0 * phi * phi / (phi + s))

    def weight(self, s: np.ndarray) -> np.ndarray:
        phi = self.width**2
        return np.minimum(1.0, 2.0 * phi / (phi + s)) ** 2


KERNELS: dict[str, type[RobustKernel]] = {
    "none": RobustKernel,
    "huber": Huber,
    "cauchy": Cauchy,
    "tukey": Tukey,
    "gm": GemanMcClure,
    "dcs": DCS,
}

KernelSpec = RobustKernel | str | None | Mapping[str, "RobustKernel | str | None"]


def make_kernel(name: str | None, width: float | None = None) -> RobustKernel | None:
    """Kernel by name (none, huber, cauchy, tukey, gm, dcs) and width k (whitened-error units; default per kernel)."""
    if name is None or name == "none":
        return None
    if name not in KERNELS:
        raise ValueError(f"unknown robust kernel {name!r}; choose one of {', '.join(KERNELS)}")
    cls = KERNELS[name]
    return cls() if width is None else cls(width=float(width))


def resolve_kernels(spec: KernelSpec) -> dict[str, RobustKernel | None]:
    """Kernel per edge kind {'odometry': ..., 'loop': ...} from one kernel (all edges) or a mapping by kind."""
    if isinstance(spec, Mapping):
        unknown = set(spec) - {"odometry", "loop"}
        if unknown:
            raise ValueError(f"kernel mapping keys must be 'odometry'/'loop', got {sorted(unknown)}")
        return {kind: _as_kernel(spec.get(kind)) for kind in ("odometry", "loop")}
    k = _as_kernel(spec)
    return {"odometry": k, "loop": k}


def _as_kernel(k: RobustKernel | str | None) -> RobustKernel | None:
    """A kernel object (or None) from a kernel, a name or None."""
    if isinstance(k, str):
        return make_kernel(k)
    if k is not None and type(k) is RobustKernel:
        return None
    return k


def edge_losses_and_weights(
    s: np.ndarray, is_loop: np.ndarray, kernels: dict[str, RobustKernel | None]
) -> tuple[np.ndarray, np.ndarray]:
    """Robust losses and IRLS weights (E,) of squared whitened errors s (E,), kernel chosen by edge kind."""
    loss = 0.5 * s
    weight = np.ones_like(s)
    for kind, mask in (("odometry", ~is_loop), ("loop", is_loop)):
        k = kernels.get(kind)
        if k is None or not np.any(mask):
            continue
        loss[mask] = k.loss(s[mask])
        weight[mask] = k.weight(s[mask])
    return loss, weight
