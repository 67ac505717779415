"""The Newton matrix as an operator: y = H x without assembling H (docs/method.md §3).

    H x = M x + Δt² Σ_q V⁰_q B_qᵀ A_q B_q x,   (B_q x) = Σ_i x_i ⊗ ∇w_iq F^n_q,   A_q = ∂²Ψ/∂F²₊

is one gather of the trial direction into a per-particle ΔF, a d²×d² product with A_q and the
transposed scatter: the cost of one ∇E evaluation without its SVDs, O(particles · 3^d), against
O(particles · 3^{2d}) to accumulate the matrix (plus, when the active set changes, its COO
pattern). It pays where CG needs few iterations without multigrid: on systems that the mass
dominates (implicit CFL number c Δt / Δx of a few), preconditioned by the diagonal

    diag(H)_{iγ} = m_i + Δt² Σ_q V⁰_q Σ_{βε} A^q_{γβ, γε} b_{iqβ} b_{iqε},   b_iq = (F^n_q)ᵀ ∇w_iq.

In 2D the products read the step's stencil table (each particle's slots and ∇w_iq,
``deformation.ParticleStencils``) and, per Newton matrix, C_q = Δt² V⁰_q Mᵀ A_q M, A_q in ∇v's
coordinates (M: ΔF = Δt ∇v F^n_q), with the diagonal from the same pass (``particle_data``); in
3D the stencil is recomputed in every product, which measured faster there.

Constrained components are identity rows and columns, as in the assembled matrix
(``hessian.constrain_values``). ``HessianOperator`` is the context of a petsc4py Python matrix
(``mult``, ``getDiagonal``: PCJACOBI works on it); collective: ``mult``, ``getDiagonal``.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from petsc4py import PETSc

from pnetsim.assembly.deformation import (
    ParticleStencils,
    add_slot_forces_2d,
    base_node_3d,
    slot_gradient_2d,
)
from pnetsim.grid import Grid


@nb.njit(cache=True)
def _prepare_2d(Hq, Fn, vol0, dt, slots, grad, C, diag):
    """C_q = Δt² V⁰_q Mᵀ A_q M, the block in ∇v's coordinates (ΔF = Δt ∇v F^n_q, so
    C_q[(a c), (a' c')] = Δt² V⁰_q Σ_{b b'} F^n_{cb} A_q[(a b), (a' b')] F^n_{c'b'}), and the
    particle part of diag H per slot from the 9 nodes' ∇w_kq (ADD into ``diag``)."""
    for q in range(slots.shape[0]):
        s = dt * dt * vol0[q]
        f00, f01, f10, f11 = Fn[q, 0, 0], Fn[q, 0, 1], Fn[q, 1, 0], Fn[q, 1, 1]
        for a in range(2):
            for e in range(2):  # the (a, e) 2×2 block: Fⁿ A_ae Fⁿᵀ
                r, c = 2 * a, 2 * e
                h00, h01 = Hq[q, r, c], Hq[q, r, c + 1]
                h10, h11 = Hq[q, r + 1, c], Hq[q, r + 1, c + 1]
                t00, t01 = f00 * h00 + f01 * h10, f00 * h01 + f01 * h11  # Fⁿ A_ae
                t10, t11 = f10 * h00 + f11 * h10, f10 * h01 + f11 * h11
                C[q, r, c] = s * (t00 * f00 + t01 * f01)
                C[q, r, c + 1] = s * (t00 * f10 + t01 * f11)
                C[q, r + 1, c] = s * (t10 * f00 + t11 * f01)
                C[q, r + 1, c + 1] = s * (t10 * f10 + t11 * f11)
        for k in range(9):
            n = slots[q, k]
            if n < 0:
                continue
            gx, gy = grad[q, k, 0], grad[q, k, 1]
            for g in range(2):
                r = 2 * g
                acc = C[q, r, r] * gx * gx + C[q, r + 1, r + 1] * gy * gy
                acc += (C[q, r, r + 1] + C[q, r + 1, r]) * gx * gy
                diag[n, g] += acc


@nb.njit(cache=True)
def _apply_2d(slots, grad, C, u, f):
    for q in range(slots.shape[0]):
        g0, g1, g2, g3 = slot_gradient_2d(slots, grad, u, q, 0.0, 0.0, 0.0, 0.0)
        # C_q times it, in scalars rather than small work arrays
        p0 = C[q, 0, 0] * g0 + C[q, 0, 1] * g1 + C[q, 0, 2] * g2 + C[q, 0, 3] * g3
        p1 = C[q, 1, 0] * g0 + C[q, 1, 1] * g1 + C[q, 1, 2] * g2 + C[q, 1, 3] * g3
        p2 = C[q, 2, 0] * g0 + C[q, 2, 1] * g1 + C[q, 2, 2] * g2 + C[q, 2, 3] * g3
        p3 = C[q, 3, 0] * g0 + C[q, 3, 1] * g1 + C[q, 3, 2] * g2 + C[q, 3, 3] * g3
        add_slot_forces_2d(slots, grad, q, p0, p1, p2, p3, f)


@nb.njit(cache=True)
def _apply_3d(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, u, f):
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
                    n = node_slot[row + i]
                    if n < 0:
                        continue
                    gx, gy, gz = dwx[i] * wyz, wx[i] * dyz, wx[i] * ydz
                    for a in range(3):
                        ua = u[n, a]
                        G[a, 0] += ua * gx
                        G[a, 1] += ua * gy
                        G[a, 2] += ua * gz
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
                    n = node_slot[row + i]
                    if n < 0:
                        continue
                    gx, gy, gz = dwx[i] * wyz, wx[i] * dyz, wx[i] * ydz
                    for a in range(3):
                        f[n, a] += A[a, 0] * gx + A[a, 1] * gy + A[a, 2] * gz


@nb.njit(cache=True)
def _diagonal_3d(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, diag):
    """diag H's particle part: per component γ, ∇w_iqᵀ C_γ ∇w_iq with C_γ = Δt² V⁰_q F^n_q
    A^q_{γ·,γ·} (F^n_q)ᵀ, A_q's γ-th diagonal 3×3 block carried to ∇w once per particle rather
    than b_iq = (F^n_q)ᵀ ∇w_iq formed at each of the 27 nodes (half the time:
    bench/README.md, "The 3D Jacobi diagonal")."""
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    T = np.empty((3, 3))
    C = np.empty((3, 6))  # per γ: c00, c11, c22, c01 + c10, c02 + c20, c12 + c21
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        s = dt * dt * vol0[q]
        for g in range(3):
            for a in range(3):  # T = Fⁿ A_γγ
                for e in range(3):
                    acc = 0.0
                    for b in range(3):
                        acc += Fn[q, a, b] * Hq[q, 3 * g + b, 3 * g + e]
                    T[a, e] = acc
            m00 = T[0, 0] * Fn[q, 0, 0] + T[0, 1] * Fn[q, 0, 1] + T[0, 2] * Fn[q, 0, 2]
            m11 = T[1, 0] * Fn[q, 1, 0] + T[1, 1] * Fn[q, 1, 1] + T[1, 2] * Fn[q, 1, 2]
            m22 = T[2, 0] * Fn[q, 2, 0] + T[2, 1] * Fn[q, 2, 1] + T[2, 2] * Fn[q, 2, 2]
            m01 = T[0, 0] * Fn[q, 1, 0] + T[0, 1] * Fn[q, 1, 1] + T[0, 2] * Fn[q, 1, 2]
            m10 = T[1, 0] * Fn[q, 0, 0] + T[1, 1] * Fn[q, 0, 1] + T[1, 2] * Fn[q, 0, 2]
            m02 = T[0, 0] * Fn[q, 2, 0] + T[0, 1] * Fn[q, 2, 1] + T[0, 2] * Fn[q, 2, 2]
            m20 = T[2, 0] * Fn[q, 0, 0] + T[2, 1] * Fn[q, 0, 1] + T[2, 2] * Fn[q, 0, 2]
            m12 = T[1, 0] * Fn[q, 2, 0] + T[1, 1] * Fn[q, 2, 1] + T[1, 2] * Fn[q, 2, 2]
            m21 = T[2, 0] * Fn[q, 1, 0] + T[2, 1] * Fn[q, 1, 1] + T[2, 2] * Fn[q, 1, 2]
            C[g, 0], C[g, 1], C[g, 2] = s * m00, s * m11, s * m22
            C[g, 3], C[g, 4], C[g, 5] = s * (m01 + m10), s * (m02 + m20), s * (m12 + m21)
        for k in range(3):
            for j in range(3):
                row = flat0 + k * sz + j * sy
                wyz, dyz, ydz = wy[j] * wz[k], dwy[j] * wz[k], wy[j] * dwz[k]
                for i in range(3):
                    n = node_slot[row + i]
                    if n < 0:
                        continue
                    gx, gy, gz = dwx[i] * wyz, wx[i] * dyz, wx[i] * ydz
                    xx, yy, zz, xy, xz, yz = gx * gx, gy * gy, gz * gz, gx * gy, gx * gz, gy * gz
                    for g in range(3):
                        diag[n, g] += (
                            C[g, 0] * xx + C[g, 1] * yy + C[g, 2] * zz
                            + C[g, 3] * xy + C[g, 4] * xz + C[g, 5] * yz
                        )  # fmt: skip


def particle_data(
    Hq, Fn, vol0, dt, stencils: ParticleStencils, n_slots: int, reuse: tuple | None = None
) -> tuple:
    """What the products read per particle, prepared once per Newton matrix. 2D: the step's
    stencil table (each particle's 9 slots and ∇w_iq, ``stencils``), C_q = Δt² V⁰_q Mᵀ A_q M in
    ∇v's coordinates (``_prepare_2d``), so a product reads them instead of recomputing the
    weights (``bench/assembly_bench.py``), and diag H's particle part on the ``n_slots``
    slots, accumulated in the same pass; C is written into that of ``reuse`` (an earlier
    result) where the particle count is the same. 3D: the inputs as they are: there the
    27-node stencil's 0.8 kB per particle made products slower than recomputing it."""
    st = stencils
    if st.dim == 2:
        n = Fn.shape[0]
        if reuse is not None and len(reuse) == 4 and reuse[2].shape[0] == n:
            C = reuse[2]
        else:
            C = np.empty((n, 4, 4))
        diag = np.zeros((n_slots, 2))
        _prepare_2d(Hq, Fn, vol0, dt, st.slots, st.grad, C, diag)
        return st.slots, st.grad, C, diag
    return Hq, Fn, vol0, dt, st.x, st.inv_dx, st.origin, st.strides, st.node_slot


def apply_hessian(data: tuple, u, f) -> None:
    """f[i] += Δt² Σ_q V⁰_q Σ_j B_iqᵀ A_q B_jq u_j (ADD): the particle part of H u, on the
    slots (``ActiveSystem.node_slot`` of each node of the ghosted block; −1: no unknown);
    ``data`` from ``particle_data``."""
    if u.shape[1] == 2:
        _apply_2d(*data[:3], u, f)
    else:
        _apply_3d(*data, u, f)


def hessian_diagonal(data: tuple, diag) -> None:
    """diag[i, γ] += Δt² Σ_q V⁰_q b_iqᵀ A^q_{γ·,γ·} b_iq (ADD): diag H's particle part, on
    the slots (2D: tabulated by ``particle_data``)."""
    if diag.shape[1] == 2:
        diag += data[3]
    else:
        _diagonal_3d(*data, diag)


class HessianOperator:
    """Context of the Python matrix y = H x on an ``ActiveSystem``'s DOFs (module doc).

    The kernels work on the system's *slots* (its active nodes in the ghosted block): the
    system's ``SlotExchange`` brings the direction's ghost slots from their owners and adds the
    products of ghost slots back, so a product costs O(particles + active nodes), not O(grid
    nodes).
    ``set_particles`` hands it the particles' A_q for the current Newton step; ``resize``
    makes a new matrix after the system's numbering changed."""

    def __init__(self, grid: Grid, system) -> None:
        self.grid, self.system = grid, system
        self.mat: PETSc.Mat | None = None
        self._data: tuple | None = None
        self._fixed: np.ndarray | None = None

    def resize(self) -> PETSc.Mat:
        """A new matrix of the system's current size (the old one is destroyed). Collective."""
        self._free()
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
        stencils: ParticleStencils,
        fixed: np.ndarray,
    ) -> None:
        """A_q per particle (``Hq``, (N, d², d²)), F^n, V⁰, Δt, the step's stencils, and the
        constrained DOFs (bool, active layout) of the operator from now on."""
        n_slots = self.system.slot_global.shape[0]
        self._data = particle_data(Hq, Fn, vol0, dt, stencils, n_slots, self._data)
        self._fixed = fixed

    def _particle_part(self, kernel, u: np.ndarray | None, out: PETSc.Vec) -> None:
        """out ← ``kernel``'s sum over the particles (of the direction ``u``, if any), added
        over the slots of every rank (``ActiveSystem.slots``). Collective."""
        slots = self.system.slots()
        f = slots.contributions()
        if u is None:
            kernel(self._data, f)
        else:
            kernel(self._data, slots.to_slots(u), f)
        slots.add_into(out)

    def mult(self, mat: PETSc.Mat, X: PETSc.Vec, Y: PETSc.Vec) -> None:
        """Y ← H X. Collective."""
        x = X.getArray(readonly=True)
        u = x.copy()
        u[self._fixed] = 0.0
        self._particle_part(apply_hessian, u, Y)
        y = Y.getArray()
        y += self.system.dof_mass * u
        y[self._fixed] = x[self._fixed]

    def getDiagonal(self, mat: PETSc.Mat, D: PETSc.Vec) -> None:
        """D ← diag(H) (petsc4py's name for the method). Collective."""
        self._particle_part(hessian_diagonal, None, D)
        diag = D.getArray()
        diag += self.system.dof_mass
        diag[self._fixed] = 1.0

    def _free(self) -> None:
        if self.mat is not None:
            self.mat.destroy()
            self.mat = None

    def close(self) -> None:
        """Free the matrix and work vectors (not ``destroy``: petsc4py calls a context's
        ``destroy(mat)`` when its matrix is destroyed)."""
        self._free()
