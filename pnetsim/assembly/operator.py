"""The Newton matrix as an operator: y = H x without assembling H (docs/method.md §3).

    H x = M x + Δt² Σ_q V⁰_q B_qᵀ A_q B_q x,   (B_q x) = Σ_i x_i ⊗ ∇w_iq F^n_q,   A_q = ∂²Ψ/∂F²₊

is one gather of the trial direction into a per-particle ΔF, a d²×d² product with A_q and the
transposed scatter: the cost of one ∇E evaluation without its SVDs, O(particles · 3^d), against
O(particles · 3^{2d}) to accumulate the matrix (plus, when the active set changes, its COO
pattern). It pays where CG needs few iterations without multigrid: on systems that the mass
dominates (implicit CFL number c Δt / Δx of a few), preconditioned by the diagonal

    diag(H)_{iγ} = m_i + Δt² Σ_q V⁰_q Σ_{βε} A^q_{γβ, γε} b_{iqβ} b_{iqε},   b_iq = (F^n_q)ᵀ ∇w_iq.

Constrained components are identity rows and columns, as in the assembled matrix
(``hessian.constrain_values``). ``HessianOperator`` is the context of a petsc4py Python matrix
(``mult``, ``getDiagonal``: PCJACOBI works on it); collective: ``mult``, ``getDiagonal``.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from petsc4py import PETSc

from pnetsim.assembly.deformation import base_node_2d, base_node_3d
from pnetsim.assembly.stencil import particle_stencil
from pnetsim.grid import Grid


@nb.njit(cache=True)
def _apply_2d(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_u, grid_f):
    sy = strides[1]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    dF, dP = np.empty(4), np.empty(4)
    for q in range(x.shape[0]):
        flat0 = base_node_2d(x, q, inv_dx, origin, sy, wx, dwx, wy, dwy)
        g00 = g01 = g10 = g11 = 0.0
        for j in range(3):
            row = flat0 + j * sy
            for i in range(3):
                n = row + i
                gx, gy = dwx[i] * wy[j], wx[i] * dwy[j]
                u0, u1 = grid_u[n, 0], grid_u[n, 1]
                g00 += u0 * gx
                g01 += u0 * gy
                g10 += u1 * gx
                g11 += u1 * gy
        for b in range(2):
            f0, f1 = Fn[q, 0, b], Fn[q, 1, b]
            dF[b] = dt * (g00 * f0 + g01 * f1)
            dF[2 + b] = dt * (g10 * f0 + g11 * f1)
        for k in range(4):
            dP[k] = Hq[q, k, 0] * dF[0] + Hq[q, k, 1] * dF[1] + Hq[q, k, 2] * dF[2]
            dP[k] += Hq[q, k, 3] * dF[3]
        s = dt * vol0[q]
        a00 = s * (dP[0] * Fn[q, 0, 0] + dP[1] * Fn[q, 0, 1])
        a01 = s * (dP[0] * Fn[q, 1, 0] + dP[1] * Fn[q, 1, 1])
        a10 = s * (dP[2] * Fn[q, 0, 0] + dP[3] * Fn[q, 0, 1])
        a11 = s * (dP[2] * Fn[q, 1, 0] + dP[3] * Fn[q, 1, 1])
        for j in range(3):
            row = flat0 + j * sy
            for i in range(3):
                n = row + i
                gx, gy = dwx[i] * wy[j], wx[i] * dwy[j]
                grid_f[n, 0] += a00 * gx + a01 * gy
                grid_f[n, 1] += a10 * gx + a11 * gy


@nb.njit(cache=True)
def _apply_3d(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_u, grid_f):
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    G, A = np.empty((3, 3)), np.empty((3, 3))
    dF, dP = np.empty(9), np.empty(9)
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        G[:] = 0.0
        for k in range(3):
            for j in range(3):
                row = flat0 + k * sz + j * sy
                wyz, dyz, ydz = wy[j] * wz[k], dwy[j] * wz[k], wy[j] * dwz[k]
                for i in range(3):
                    n = row + i
                    gx, gy, gz = dwx[i] * wyz, wx[i] * dyz, wx[i] * ydz
                    for a in range(3):
                        u = grid_u[n, a]
                        G[a, 0] += u * gx
                        G[a, 1] += u * gy
                        G[a, 2] += u * gz
        for a in range(3):
            for b in range(3):
                dF[3 * a + b] = dt * (
                    G[a, 0] * Fn[q, 0, b] + G[a, 1] * Fn[q, 1, b] + G[a, 2] * Fn[q, 2, b]
                )
        for r in range(9):
            acc = 0.0
            for c in range(9):
                acc += Hq[q, r, c] * dF[c]
            dP[r] = acc
        s = dt * vol0[q]
        for a in range(3):
            for b in range(3):
                A[a, b] = s * (
                    dP[3 * a] * Fn[q, b, 0]
                    + dP[3 * a + 1] * Fn[q, b, 1]
                    + dP[3 * a + 2] * Fn[q, b, 2]
                )
        for k in range(3):
            for j in range(3):
                row = flat0 + k * sz + j * sy
                wyz, dyz, ydz = wy[j] * wz[k], dwy[j] * wz[k], wy[j] * dwz[k]
                for i in range(3):
                    n = row + i
                    gx, gy, gz = dwx[i] * wyz, wx[i] * dyz, wx[i] * ydz
                    for a in range(3):
                        grid_f[n, a] += A[a, 0] * gx + A[a, 1] * gy + A[a, 2] * gz


@nb.njit(cache=True)
def _diagonal_kernel(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_diag):
    d = x.shape[1]
    W, DW = np.empty((3, 3)), np.empty((3, 3))
    idx, grad, loc = np.empty(27, np.int64), np.empty((27, 3)), np.empty((27, 3), np.int64)
    b = np.empty(3)
    for q in range(x.shape[0]):
        nn = particle_stencil(x, q, inv_dx, origin, strides, W, DW, idx, grad, loc)
        s = dt * dt * vol0[q]
        for n in range(nn):
            for e in range(d):
                acc = 0.0
                for a in range(d):
                    acc += Fn[q, a, e] * grad[n, a]
                b[e] = acc
            for g in range(d):
                acc = 0.0
                for e in range(d):
                    for f in range(d):
                        acc += Hq[q, g * d + e, g * d + f] * b[e] * b[f]
                grid_diag[idx[n], g] += s * acc


def apply_hessian(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_u, grid_f) -> None:
    """grid_f[i] += Δt² Σ_q V⁰_q Σ_j B_iqᵀ A_q B_jq u_j (ADD): the particle part of H u."""
    kernel = _apply_2d if x.shape[1] == 2 else _apply_3d
    kernel(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_u, grid_f)


def hessian_diagonal(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_diag) -> None:
    """grid_diag[i, γ] += Δt² Σ_q V⁰_q b_iqᵀ A^q_{γ·,γ·} b_iq (ADD): diag H's particle part."""
    _diagonal_kernel(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, grid_diag)


class HessianOperator:
    """Context of the Python matrix y = H x on an ``ActiveSystem``'s DOFs (module doc).

    ``set_particles`` hands it the particles' A_q for the current Newton step; ``resize``
    makes a new matrix after the system's numbering changed."""

    def __init__(self, grid: Grid, system) -> None:
        self.grid, self.system = grid, system
        self._u, self._u_local = grid.create_global(), grid.create_local()
        self._f, self._f_local = grid.create_global(), grid.create_local()
        self.mat: PETSc.Mat | None = None
        self._args: tuple | None = None

    def resize(self) -> PETSc.Mat:
        """A new matrix of the system's current size (the old one is destroyed)."""
        if self.mat is not None:
            self.mat.destroy()
        sys, d = self.system, self.grid.dim
        n, n_global = sys.n_local * d, sys.n_nodes * d
        mat = PETSc.Mat().createPython(((n, n_global), (n, n_global)), self, comm=self.grid.comm)
        mat.setBlockSize(d)
        mat.setUp()
        mat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        mat.setOption(PETSc.Mat.Option.SPD, True)
        self.mat = mat
        return mat

    def set_particles(
        self,
        Hq: np.ndarray,
        Fn: np.ndarray,
        vol0: np.ndarray,
        dt: float,
        x: np.ndarray,
        fixed: np.ndarray,
    ) -> None:
        """A_q per particle (``Hq``, (N, d², d²)), F^n, V⁰, Δt, positions, and the
        constrained DOFs (bool, active layout) of the operator from now on."""
        self._args = (Hq, Fn, vol0, dt, x)
        self._fixed = fixed

    def _particle_part(self, kernel, u: np.ndarray | None, out: np.ndarray) -> None:
        """out ← the active DOFs of ``kernel``'s grid sum (over ``u`` on the grid, if any)."""
        grid, sys = self.grid, self.system
        if u is not None:
            sys.to_grid(u, self._u)
            grid.da.globalToLocal(self._u, self._u_local)
        self._f_local.zeroEntries()
        Hq, Fn, vol0, dt, x = self._args
        target = self._f_local.getArray().reshape(-1, grid.dim)
        if u is None:
            kernel(Hq, Fn, vol0, dt, x, grid.inv_dx, sys.origin, sys.strides, target)
        else:
            u_grid = self._u_local.getArray(readonly=True).reshape(-1, grid.dim)
            kernel(Hq, Fn, vol0, dt, x, grid.inv_dx, sys.origin, sys.strides, u_grid, target)
        self._f.zeroEntries()
        grid.da.localToGlobal(self._f_local, self._f, addv=PETSc.InsertMode.ADD)
        sys.from_grid(self._f, out)

    def mult(self, mat: PETSc.Mat, X: PETSc.Vec, Y: PETSc.Vec) -> None:
        """Y ← H X. Collective."""
        x = X.getArray(readonly=True)
        u = x.copy()
        u[self._fixed] = 0.0
        y = Y.getArray()
        self._particle_part(apply_hessian, u, y)
        y += self.system.dof_mass * u
        y[self._fixed] = x[self._fixed]

    def getDiagonal(self, mat: PETSc.Mat, D: PETSc.Vec) -> None:
        """D ← diag(H) (petsc4py's name for the method). Collective."""
        diag = D.getArray()
        self._particle_part(hessian_diagonal, None, diag)
        diag += self.system.dof_mass
        diag[self._fixed] = 1.0

    def close(self) -> None:
        """Free the work vectors and the matrix (not ``destroy``: petsc4py calls a context's
        ``destroy(mat)`` when its matrix is destroyed)."""
        for vec in (self._u, self._u_local, self._f, self._f_local):
            vec.destroy()
        if self.mat is not None:
            self.mat.destroy()
