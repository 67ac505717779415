"""The implicit solver's particle ↔ grid maps for trial grid velocities (docs/method.md §3).

Gather, for trial velocities ``v`` on the grid and without moving particles,

    F_q(v) = (I + Δt Σ_i v_i ⊗ ∇w_iq) F^n_q,

and its transpose, the scatter of per-particle first Piola-Kirchhoff stresses ``P_q`` into
grid forces (the internal-force part of ∇E):

    f_i = Δt Σ_q V⁰_q P_q (F^n_q)ᵀ ∇w_iq    (= Σ_q V⁰_q ∂Ψ(F_q(v))/∂v_i).

The trial velocities live on the system's *slots* (``ActiveSystem.node_slot``: each node of
the ghosted block has a slot index, or −1 where it is no unknown), so a call costs
O(particles + active nodes) whatever the grid's size; a node without a slot contributes
the velocity ``light`` holds for it (the prescribed velocity of a light node, zero on empty
ones). Forces go to the slots only: nodes without one are no unknowns. Positions are
indexed through the ghosted block's global origin and ``block_strides``; every particle's
stencil lies inside the block. Particles do not move while a step is solved, so
``ParticleStencils`` keeps what the two maps read for the whole step: in 2D a table of each
particle's 9 slots and ∇w_iq, and the light nodes' part of Σ_i v_i ⊗ ∇w_iq (the Newton
operator's products read the same table, ``assembly.operator``); in 3D the kernels recompute
the weights in every call and sum-factorize the tensor-product gradients along x-lines
(``slot_gradient_3d``, ``add_slot_forces_3d``, which the operator's products share). One
compiled kernel per dimension (``assembly.stencil`` gives the same nodes and gradients
through per-node arrays, for the Hessian).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pnetsim.assembly.bspline import axis_weights


@nb.njit(cache=True, inline="always")
def base_node_2d(x, q, inv_dx, origin, sy, wx, dwx, wy, dwy):
    """Fill particle ``q``'s per-axis weights; return the flat index of its base node."""
    bx, _ = axis_weights(x[q, 0], inv_dx, wx, dwx)
    by, _ = axis_weights(x[q, 1], inv_dx, wy, dwy)
    return (bx - origin[0]) + (by - origin[1]) * sy


@nb.njit(cache=True, inline="always")
def base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz):
    """Fill particle ``q``'s per-axis weights; return the flat index of its base node."""
    bx, _ = axis_weights(x[q, 0], inv_dx, wx, dwx)
    by, _ = axis_weights(x[q, 1], inv_dx, wy, dwy)
    bz, _ = axis_weights(x[q, 2], inv_dx, wz, dwz)
    return (bx - origin[0]) + (by - origin[1]) * sy + (bz - origin[2]) * sz


@nb.njit(cache=True)
def _tabulate_2d(x, inv_dx, origin, strides, node_slot, light, slots, grad, light_grad):
    """slots[q, k], grad[q, k] ← the slot (−1: none) and ∇w_kq of the 9 nodes k of particle q
    (row-major); light_grad[q] ← Σ_k light_k ⊗ ∇w_kq over its nodes without a slot."""
    sy = strides[1]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for q in range(x.shape[0]):
        flat0 = base_node_2d(x, q, inv_dx, origin, sy, wx, dwx, wy, dwy)
        l00 = l01 = l10 = l11 = 0.0
        for j in range(3):
            for i in range(3):
                k = 3 * j + i
                n = flat0 + j * sy + i
                gx, gy = dwx[i] * wy[j], wx[i] * dwy[j]
                grad[q, k, 0], grad[q, k, 1] = gx, gy
                s = node_slot[n]
                slots[q, k] = s
                if s < 0:
                    u0, u1 = light[n, 0], light[n, 1]
                    l00 += u0 * gx
                    l01 += u0 * gy
                    l10 += u1 * gx
                    l11 += u1 * gy
        light_grad[q, 0, 0], light_grad[q, 0, 1] = l00, l01
        light_grad[q, 1, 0], light_grad[q, 1, 1] = l10, l11


@nb.njit(cache=True, inline="always")
def slot_gradient_2d(slots, grad, u, q, g00, g01, g10, g11):
    """(g00, g01, g10, g11) + Σ_k u[slot_k] ⊗ ∇w_kq (row-major) over particle q's tabulated
    nodes that have a slot (``ParticleStencils``): the gather of F(v) and of a Newton
    direction."""
    for k in range(9):
        s = slots[q, k]
        if s < 0:  # no unknown here
            continue
        gx, gy = grad[q, k, 0], grad[q, k, 1]
        u0, u1 = u[s, 0], u[s, 1]
        g00 += u0 * gx
        g01 += u0 * gy
        g10 += u1 * gx
        g11 += u1 * gy
    return g00, g01, g10, g11


@nb.njit(cache=True, inline="always")
def add_slot_forces_2d(slots, grad, q, a00, a01, a10, a11, f):
    """f[slot_k] += A ∇w_kq, A = [[a00, a01], [a10, a11]], over particle q's tabulated nodes
    that have a slot: the scatter of a stress and of a Newton product (the gather's
    transpose)."""
    for k in range(9):
        s = slots[q, k]
        if s < 0:  # no unknown: its force is nobody's
            continue
        gx, gy = grad[q, k, 0], grad[q, k, 1]
        f[s, 0] += a00 * gx + a01 * gy
        f[s, 1] += a10 * gx + a11 * gy


@nb.njit(cache=True)
def _gather_2d(slots, grad, light_grad, u, dt, Fn, F):
    for q in range(slots.shape[0]):
        g00, g01, g10, g11 = slot_gradient_2d(
            slots, grad, u, q, light_grad[q, 0, 0], light_grad[q, 0, 1], light_grad[q, 1, 0],
            light_grad[q, 1, 1],
        )  # fmt: skip
        for b in range(2):
            f0, f1 = Fn[q, 0, b], Fn[q, 1, b]
            F[q, 0, b] = f0 + dt * (g00 * f0 + g01 * f1)
            F[q, 1, b] = f1 + dt * (g10 * f0 + g11 * f1)


@nb.njit(cache=True, inline="always")
def slot_gradient_3d(u, light, node_slot, flat0, sy, sz, wx, dwx, wy, dwy, wz, dwz):
    """Σ_i v_i ⊗ ∇w_iq (row-major, 9 scalars) over the 27 nodes from ``flat0``: v_i = u[slot]
    where node i has a slot, else ``light[i]``, or nothing where ``light`` is None (a Newton
    direction: zero off the unknowns; numba prunes the branch). Sum-factorized: ∇w_i = (w'_x
    w_y w_z, w_x w'_y w_z, w_x w_y w'_z), so each x-line of three nodes contributes its sums
    Σ v w'_x and Σ v w_x, weighted once by the line's y-z factors (6 products per node instead
    of 12; bench/README.md, "Sum-factorized 3D kernels")."""
    g0 = g1 = g2 = g3 = g4 = g5 = g6 = g7 = g8 = 0.0
    for k in range(3):
        for j in range(3):
            row = flat0 + k * sz + j * sy
            x0 = x1 = x2 = y0 = y1 = y2 = 0.0  # Σ_i v_i w'_x(i), Σ_i v_i w_x(i) per component
            for i in range(3):
                n = row + i
                s = node_slot[n]
                if s >= 0:
                    u0, u1, u2 = u[s, 0], u[s, 1], u[s, 2]
                elif light is None:  # no unknown here
                    continue
                else:
                    u0, u1, u2 = light[n, 0], light[n, 1], light[n, 2]
                a, b = dwx[i], wx[i]
                x0 += u0 * a
                x1 += u1 * a
                x2 += u2 * a
                y0 += u0 * b
                y1 += u1 * b
                y2 += u2 * b
            wyz, dyz, ydz = wy[j] * wz[k], dwy[j] * wz[k], wy[j] * dwz[k]
            g0, g1, g2 = g0 + x0 * wyz, g1 + y0 * dyz, g2 + y0 * ydz
            g3, g4, g5 = g3 + x1 * wyz, g4 + y1 * dyz, g5 + y1 * ydz
            g6, g7, g8 = g6 + x2 * wyz, g7 + y2 * dyz, g8 + y2 * ydz
    return g0, g1, g2, g3, g4, g5, g6, g7, g8


@nb.njit(cache=True, inline="always")
def add_slot_forces_3d(node_slot, flat0, sy, sz, wx, dwx, wy, dwy, wz, dwz, A, f):
    """f[slot_i] += A ∇w_iq (A: 9 scalars, row-major) over the 27 nodes from ``flat0`` that
    have a slot: the scatter of a stress and of a Newton product (the gather's transpose,
    sum-factorized alike: per x-line, A's first column times the line's w_y w_z and the other
    two times its w'_y w_z and w_y w'_z, then two products per node and component)."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = A
    for k in range(3):
        for j in range(3):
            row = flat0 + k * sz + j * sy
            wyz, dyz, ydz = wy[j] * wz[k], dwy[j] * wz[k], wy[j] * dwz[k]
            x0, x1, x2 = a00 * wyz, a10 * wyz, a20 * wyz  # times w'_x(i)
            y0 = a01 * dyz + a02 * ydz  # times w_x(i)
            y1 = a11 * dyz + a12 * ydz
            y2 = a21 * dyz + a22 * ydz
            for i in range(3):
                n = node_slot[row + i]
                if n < 0:  # no unknown: its force is nobody's
                    continue
                a, b = dwx[i], wx[i]
                f[n, 0] += x0 * a + y0 * b
                f[n, 1] += x1 * a + y1 * b
                f[n, 2] += x2 * a + y2 * b


@nb.njit(cache=True)
def _gather_3d(u, light, node_slot, inv_dx, origin, strides, dt, x, Fn, F):
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        g0, g1, g2, g3, g4, g5, g6, g7, g8 = slot_gradient_3d(
            u, light, node_slot, flat0, sy, sz, wx, dwx, wy, dwy, wz, dwz
        )
        for b in range(3):
            f0, f1, f2 = Fn[q, 0, b], Fn[q, 1, b], Fn[q, 2, b]
            F[q, 0, b] = f0 + dt * (g0 * f0 + g1 * f1 + g2 * f2)
            F[q, 1, b] = f1 + dt * (g3 * f0 + g4 * f1 + g5 * f2)
            F[q, 2, b] = f2 + dt * (g6 * f0 + g7 * f1 + g8 * f2)


@nb.njit(cache=True)
def _scatter_2d(slots, grad, P, Fn, vol0, dt, f):
    for q in range(slots.shape[0]):
        s = dt * vol0[q]
        a00 = s * (P[q, 0, 0] * Fn[q, 0, 0] + P[q, 0, 1] * Fn[q, 0, 1])
        a01 = s * (P[q, 0, 0] * Fn[q, 1, 0] + P[q, 0, 1] * Fn[q, 1, 1])
        a10 = s * (P[q, 1, 0] * Fn[q, 0, 0] + P[q, 1, 1] * Fn[q, 0, 1])
        a11 = s * (P[q, 1, 0] * Fn[q, 1, 0] + P[q, 1, 1] * Fn[q, 1, 1])
        add_slot_forces_2d(slots, grad, q, a00, a01, a10, a11, f)


@nb.njit(cache=True)
def _scatter_3d(P, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, f):
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        s = dt * vol0[q]
        # A = Δt V⁰_q P_q Fⁿ_qᵀ, row-major
        a00 = s * (P[q, 0, 0] * Fn[q, 0, 0] + P[q, 0, 1] * Fn[q, 0, 1] + P[q, 0, 2] * Fn[q, 0, 2])
        a01 = s * (P[q, 0, 0] * Fn[q, 1, 0] + P[q, 0, 1] * Fn[q, 1, 1] + P[q, 0, 2] * Fn[q, 1, 2])
        a02 = s * (P[q, 0, 0] * Fn[q, 2, 0] + P[q, 0, 1] * Fn[q, 2, 1] + P[q, 0, 2] * Fn[q, 2, 2])
        a10 = s * (P[q, 1, 0] * Fn[q, 0, 0] + P[q, 1, 1] * Fn[q, 0, 1] + P[q, 1, 2] * Fn[q, 0, 2])
        a11 = s * (P[q, 1, 0] * Fn[q, 1, 0] + P[q, 1, 1] * Fn[q, 1, 1] + P[q, 1, 2] * Fn[q, 1, 2])
        a12 = s * (P[q, 1, 0] * Fn[q, 2, 0] + P[q, 1, 1] * Fn[q, 2, 1] + P[q, 1, 2] * Fn[q, 2, 2])
        a20 = s * (P[q, 2, 0] * Fn[q, 0, 0] + P[q, 2, 1] * Fn[q, 0, 1] + P[q, 2, 2] * Fn[q, 0, 2])
        a21 = s * (P[q, 2, 0] * Fn[q, 1, 0] + P[q, 2, 1] * Fn[q, 1, 1] + P[q, 2, 2] * Fn[q, 1, 2])
        a22 = s * (P[q, 2, 0] * Fn[q, 2, 0] + P[q, 2, 1] * Fn[q, 2, 1] + P[q, 2, 2] * Fn[q, 2, 2])
        add_slot_forces_3d(
            node_slot, flat0, sy, sz, wx, dwx, wy, dwy, wz, dwz,
            (a00, a01, a02, a10, a11, a12, a20, a21, a22), f,
        )  # fmt: skip


class ParticleStencils:
    """The particles' stencils on the active system's slots for one step: their positions, the
    slot numbering (``ActiveSystem.node_slot``, the ghosted block's origin and strides) and the
    light nodes' velocities ``light`` (``(block nodes, d)``, zero on empty nodes) stay fixed
    while the step is solved.

    In 2D they are tabulated once (``slots`` (N, 9), ``grad`` = ∇w_iq (N, 9, 2), and
    ``light_grad`` = Σ_{i light} v_i ⊗ ∇w_iq (N, 2, 2)): the gather and the scatter read the
    table instead of recomputing the weights, at less than half their cost. In 3D the kernels
    recompute them in every call: filling a 27-node table cost about what it saved
    (bench/README.md, "The step's stencil table")."""

    def __init__(
        self,
        x: np.ndarray,
        inv_dx: float,
        origin: np.ndarray,
        strides: np.ndarray,
        node_slot: np.ndarray,
        light: np.ndarray,
    ) -> None:
        self.x, self.inv_dx, self.origin, self.strides = x, inv_dx, origin, strides
        self.node_slot, self.light = node_slot, light
        self.dim = x.shape[1]
        if self.dim == 2:
            n = x.shape[0]
            self.slots = np.empty((n, 9), np.int32)
            self.grad = np.empty((n, 9, 2))
            self.light_grad = np.empty((n, 2, 2))
            _tabulate_2d(
                x, inv_dx, origin, strides, node_slot, light, self.slots, self.grad,
                self.light_grad,
            )  # fmt: skip

    def gather(self, u: np.ndarray, dt: float, Fn: np.ndarray, F: np.ndarray) -> None:
        """F[q] ← (I + Δt Σ_i v_i ⊗ ∇w_iq) Fn[q] for every particle, with v_i = u[slot] on the
        slots (``u`` ``(slots, d)``) and ``light[i]`` elsewhere."""
        if self.dim == 2:
            _gather_2d(self.slots, self.grad, self.light_grad, u, dt, Fn, F)
        else:
            _gather_3d(
                u, self.light, self.node_slot, self.inv_dx, self.origin, self.strides, dt,
                self.x, Fn, F,
            )  # fmt: skip

    def scatter(
        self, P: np.ndarray, Fn: np.ndarray, vol0: np.ndarray, dt: float, f: np.ndarray
    ) -> None:
        """f[slot(i)] += Δt V⁰_q P_q Fn_qᵀ ∇w_iq, summed over particles (ADD into ``f``,
        ``(slots, d)``), for the nodes i with a slot."""
        if self.dim == 2:
            _scatter_2d(self.slots, self.grad, P, Fn, vol0, dt, f)
        else:
            _scatter_3d(
                P, Fn, vol0, dt, self.x, self.inv_dx, self.origin, self.strides,
                self.node_slot, f,
            )  # fmt: skip
