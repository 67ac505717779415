"""Anderson mixing of a fixed-point iteration x ← Φ(x) on distributed vectors.

Type-II Anderson acceleration (Anderson 1965; Walker & Ni 2011, SIAM J. Numer. Anal. 49):
with residuals f_j = Φ(x_j) − x_j and the last m differences ΔF, ΔX of residuals and iterates,

    γ = argmin ‖f_j − ΔF γ‖_W,    x_{j+1} = Φ(x_j) − (ΔX + ΔF) γ,

in the norm ‖f‖²_W = Σ_i w_i f_i² of the given weights (Euclidean without). The implicit
solver weighs each velocity DOF by its node's mass, so that γ minimizes the kinetic energy of
the residual, the norm of the problem's inertia, rather than counting a light node at a body's
edge like a full one (bench/README.md: snow2d 4.2 → 3.2 F₀ iterations per step, its worst step
39 → 17). The m×m normal equations are summed over ranks (one allreduce per iteration), with
a small Tikhonov term for nearly dependent columns. The fixed point is unchanged; only the path
is.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI


class Anderson:
    """Mixes iterates of one fixed-point loop; ``reset`` when the map changes."""

    def __init__(self, depth: int, comm: MPI.Comm) -> None:
        self.depth, self.comm = depth, comm
        self.reset()

    def reset(self) -> None:
        self._dF: list[np.ndarray] = []
        self._dXF: list[np.ndarray] = []  # ΔX + ΔF, the columns the update combines
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def mix(self, x: np.ndarray, phi: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
        """The next iterate from x_j and Φ(x_j), mixed in the ``weight`` norm. Collective."""
        f = phi - x
        if self.depth == 0:
            return phi
        if self._last is not None:
            df = f - self._last[1]
            self._dF.append(df)
            self._dXF.append((x - self._last[0]) + df)
            if len(self._dF) > self.depth:
                self._dF.pop(0)
                self._dXF.pop(0)
        self._last = (x.copy(), f.copy())
        if not self._dF:
            return phi
        m = len(self._dF)
        dF = np.stack(self._dF)
        WdF = dF if weight is None else dF * weight
        local = np.empty((m, m + 1))
        np.matmul(WdF, dF.T, out=local[:, :m])
        np.matmul(WdF, f, out=local[:, m])
        normal = np.empty_like(local)
        self.comm.Allreduce(local, normal, op=MPI.SUM)  # [gram | rhs]: one reduction, buffered
        gram = normal[:, :m]
        gram += 1e-12 * max(np.trace(gram), 1e-300) * np.eye(m)
        gamma = np.linalg.solve(gram, normal[:, m])
        return phi - gamma @ np.stack(self._dXF)
