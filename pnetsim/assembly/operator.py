"""The Newton matrix as an operator: y = H x without assembling H (docs/method.md §3).

    H x = M x + Δt² Σ_q V⁰_q B_qᵀ A_q B_q x,   (B_q x) = Σ_i x_i ⊗ ∇w_iq F^n_q,   A_q = ∂²Ψ/∂F²₊

is one gather of the trial direction into a per-particle ΔF, a d²×d² product with A_q and the
transposed scatter: the cost of one ∇E evaluation without its SVDs, O(particles · 3^d), against
O(particles · 3^{2d}) to accumulate the matrix (plus, when the active set changes, its COO
pattern). It pays where CG needs few iterations without multigrid: on systems that the mass
dominates (implicit CFL number c Δt / Δx of a few), preconditioned by the diagonal

    diag(H)_{iγ} = m_i + Δt² Σ_q V⁰_q Σ_{βε} A^q_{γβ, γε} b_{iqβ} b_{iqε},   b_iq = (F^n_q)ᵀ ∇w_iq.

The products read, per Newton matrix, C_q = Δt² V⁰_q Mᵀ A_q M, A_q in ∇v's coordinates
(M: ΔF = Δt ∇v F^n_q; ``particle_data``): in 3D its upper triangle, 45 of 81 entries. In 2D
they also read the step's stencil table (each particle's slots and ∇w_iq,
``deformation.ParticleStencils``), with the diagonal from the same pass; in 3D the stencil is
recomputed in every product, which measured faster there.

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
    add_slot_forces_3d,
    base_node_3d,
    slot_gradient_2d,
    slot_gradient_3d,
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


@nb.njit(cache=True, inline="always")
def _packed(r, c):
    """Index of C[r, c], r ≤ c, in the row-major upper triangle of a 9×9 matrix (45 entries)."""
    return 9 * r - (r * (r - 1)) // 2 + (c - r)


@nb.njit(cache=True)
def _prepare_3d(Hq, Fn, vol0, dt, S):
    """S_q ← the upper triangle of C_q = Δt² V⁰_q Mᵀ A_q M (``_prepare_2d``'s block, 9×9):
    C_q[(a c), (a' c')] = Δt² V⁰_q (F^n A_{aa'} F^nᵀ)[c, c'], from A_q's upper blocks (A_q is
    symmetric)."""
    T = np.empty((3, 3))
    for q in range(Hq.shape[0]):
        s = dt * dt * vol0[q]
        for a in range(3):
            for e in range(a, 3):  # the (a, e) 3×3 block: Fⁿ A_ae Fⁿᵀ
                for c in range(3):
                    for b2 in range(3):
                        acc = 0.0
                        for b in range(3):
                            acc += Fn[q, c, b] * Hq[q, 3 * a + b, 3 * e + b2]
                        T[c, b2] = acc
                for c in range(3):
                    r = 3 * a + c
                    for c2 in range(c if e == a else 0, 3):
                        S[q, _packed(r, 3 * e + c2)] = s * (
                            T[c, 0] * Fn[q, c2, 0] + T[c, 1] * Fn[q, c2, 1] + T[c, 2] * Fn[q, c2, 2]
                        )


@nb.njit(cache=True, inline="always")
def _packed_times(S, q, g):
    """C_q g (9 scalars) for C_q's upper triangle in ``S[q]`` (C[r, c] = C[c, r] =
    S[q, _packed(min(r, c), max(r, c))]), written out so that g and the result stay in
    registers."""
    g0, g1, g2, g3, g4, g5, g6, g7, g8 = g
    return (
        S[q, 0] * g0 + S[q, 1] * g1 + S[q, 2] * g2 + S[q, 3] * g3 + S[q, 4] * g4
        + S[q, 5] * g5 + S[q, 6] * g6 + S[q, 7] * g7 + S[q, 8] * g8,
        S[q, 1] * g0 + S[q, 9] * g1 + S[q, 10] * g2 + S[q, 11] * g3 + S[q, 12] * g4
        + S[q, 13] * g5 + S[q, 14] * g6 + S[q, 15] * g7 + S[q, 16] * g8,
        S[q, 2] * g0 + S[q, 10] * g1 + S[q, 17] * g2 + S[q, 18] * g3 + S[q, 19] * g4
        + S[q, 20] * g5 + S[q, 21] * g6 + S[q, 22] * g7 + S[q, 23] * g8,
        S[q, 3] * g0 + S[q, 11] * g1 + S[q, 18] * g2 + S[q, 24] * g3 + S[q, 25] * g4
        + S[q, 26] * g5 + S[q, 27] * g6 + S[q, 28] * g7 + S[q, 29] * g8,
        S[q, 4] * g0 + S[q, 12] * g1 + S[q, 19] * g2 + S[q, 25] * g3 + S[q, 30] * g4
        + S[q, 31] * g5 + S[q, 32] * g6 + S[q, 33] * g7 + S[q, 34] * g8,
        S[q, 5] * g0 + S[q, 13] * g1 + S[q, 20] * g2 + S[q, 26] * g3 + S[q, 31] * g4
        + S[q, 35] * g5 + S[q, 36] * g6 + S[q, 37] * g7 + S[q, 38] * g8,
        S[q, 6] * g0 + S[q, 14] * g1 + S[q, 21] * g2 + S[q, 27] * g3 + S[q, 32] * g4
        + S[q, 36] * g5 + S[q, 39] * g6 + S[q, 40] * g7 + S[q, 41] * g8,
        S[q, 7] * g0 + S[q, 15] * g1 + S[q, 22] * g2 + S[q, 28] * g3 + S[q, 33] * g4
        + S[q, 37] * g5 + S[q, 40] * g6 + S[q, 42] * g7 + S[q, 43] * g8,
        S[q, 8] * g0 + S[q, 16] * g1 + S[q, 23] * g2 + S[q, 29] * g3 + S[q, 34] * g4
        + S[q, 38] * g5 + S[q, 41] * g6 + S[q, 43] * g7 + S[q, 44] * g8,
    )  # fmt: skip


@nb.njit(cache=True)
def _apply_3d(S, x, inv_dx, origin, strides, node_slot, u, f):
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        g = slot_gradient_3d(u, None, node_slot, flat0, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        p = _packed_times(S, q, g)
        add_slot_forces_3d(node_slot, flat0, sy, sz, wx, dwx, wy, dwy, wz, dwz, p, f)


@nb.njit(cache=True)
def _diagonal_3d(S, x, inv_dx, origin, strides, node_slot, diag):
    """diag H's particle part: per component γ, ∇w_iqᵀ C_γγ ∇w_iq with C_γγ the γ-th diagonal
    3×3 block of C_q (``_prepare_3d``)."""
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    C = np.empty((3, 6))  # per γ: c00, c11, c22, c01 + c10, c02 + c20, c12 + c21
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        for g in range(3):
            r = 3 * g
            C[g, 0], C[g, 1] = S[q, _packed(r, r)], S[q, _packed(r + 1, r + 1)]
            C[g, 2], C[g, 3] = S[q, _packed(r + 2, r + 2)], 2.0 * S[q, _packed(r, r + 1)]
            C[g, 4], C[g, 5] = 2.0 * S[q, _packed(r, r + 2)], 2.0 * S[q, _packed(r + 1, r + 2)]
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
    """What the products read per particle, prepared once per Newton matrix: C_q = Δt² V⁰_q
    Mᵀ A_q M in ∇v's coordinates, so that a product needs neither F^n nor A_q
    (``bench/assembly_bench.py``). 2D: C_q in full (``_prepare_2d``), the step's stencil
    table (each particle's 9 slots and ∇w_iq, ``stencils``), which the products read instead
    of recomputing the weights, and diag H's particle part on the ``n_slots`` slots,
    accumulated in the same pass. 3D: C_q's upper triangle (``_prepare_3d``) and the
    stencil's inputs: there the 27-node table's 0.8 kB per particle made products slower than
    recomputing the weights. C is written into that of ``reuse`` (an earlier result) where
    the particle count is the same."""
    st, n = stencils, Fn.shape[0]
    if st.dim == 2:
        if reuse is not None and len(reuse) == 4 and reuse[2].shape[0] == n:
            C = reuse[2]
        else:
            C = np.empty((n, 4, 4))
        diag = np.zeros((n_slots, 2))
        _prepare_2d(Hq, Fn, vol0, dt, st.slots, st.grad, C, diag)
        return st.slots, st.grad, C, diag
    if reuse is not None and len(reuse) == 6 and reuse[0].shape[0] == n:
        S = reuse[0]
    else:
        S = np.empty((n, 45))
    _prepare_3d(Hq, Fn, vol0, dt, S)
    return S, st.x, st.inv_dx, st.origin, st.strides, st.node_slot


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
