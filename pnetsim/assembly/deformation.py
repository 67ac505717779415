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
stencil lies inside the block. One compiled kernel per dimension, its loops over the 3^d
nodes unrolled (``assembly.stencil`` gives the same nodes and gradients through per-node
arrays, for the Hessian).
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
def _gather_2d(u, light, node_slot, inv_dx, origin, strides, dt, x, Fn, F):
    sy = strides[1]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for q in range(x.shape[0]):
        flat0 = base_node_2d(x, q, inv_dx, origin, sy, wx, dwx, wy, dwy)
        g00 = g01 = g10 = g11 = 0.0
        for j in range(3):
            row = flat0 + j * sy
            for i in range(3):
                n = row + i
                gx = dwx[i] * wy[j]
                gy = wx[i] * dwy[j]
                s = node_slot[n]
                if s >= 0:
                    u0, u1 = u[s, 0], u[s, 1]
                else:
                    u0, u1 = light[n, 0], light[n, 1]
                g00 += u0 * gx
                g01 += u0 * gy
                g10 += u1 * gx
                g11 += u1 * gy
        for b in range(2):
            f0, f1 = Fn[q, 0, b], Fn[q, 1, b]
            F[q, 0, b] = f0 + dt * (g00 * f0 + g01 * f1)
            F[q, 1, b] = f1 + dt * (g10 * f0 + g11 * f1)


@nb.njit(cache=True)
def _gather_3d(u, light, node_slot, inv_dx, origin, strides, dt, x, Fn, F):
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    G = np.empty((3, 3))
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
                    s = node_slot[n]
                    for a in range(3):
                        ua = u[s, a] if s >= 0 else light[n, a]
                        G[a, 0] += ua * gx
                        G[a, 1] += ua * gy
                        G[a, 2] += ua * gz
        for a in range(3):
            for b in range(3):
                F[q, a, b] = Fn[q, a, b] + dt * (
                    G[a, 0] * Fn[q, 0, b] + G[a, 1] * Fn[q, 1, b] + G[a, 2] * Fn[q, 2, b]
                )


def gather_deformation(u, light, node_slot, inv_dx, origin, strides, dt, x, Fn, F):
    """F[q] ← (I + Δt Σ_i v_i ⊗ ∇w_iq) Fn[q] for every particle, with v_i = u[slot] on the
    slots (``u`` ``(slots, d)``) and ``light[i]`` elsewhere (``(block nodes, d)``)."""
    kernel = _gather_2d if x.shape[1] == 2 else _gather_3d
    kernel(u, light, node_slot, inv_dx, origin, strides, dt, x, Fn, F)


@nb.njit(cache=True)
def _scatter_2d(P, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, f):
    sy = strides[1]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for q in range(x.shape[0]):
        flat0 = base_node_2d(x, q, inv_dx, origin, sy, wx, dwx, wy, dwy)
        s = dt * vol0[q]
        a00 = s * (P[q, 0, 0] * Fn[q, 0, 0] + P[q, 0, 1] * Fn[q, 0, 1])
        a01 = s * (P[q, 0, 0] * Fn[q, 1, 0] + P[q, 0, 1] * Fn[q, 1, 1])
        a10 = s * (P[q, 1, 0] * Fn[q, 0, 0] + P[q, 1, 1] * Fn[q, 0, 1])
        a11 = s * (P[q, 1, 0] * Fn[q, 1, 0] + P[q, 1, 1] * Fn[q, 1, 1])
        for j in range(3):
            row = flat0 + j * sy
            for i in range(3):
                sl = node_slot[row + i]
                if sl < 0:  # no unknown: its force is nobody's
                    continue
                gx = dwx[i] * wy[j]
                gy = wx[i] * dwy[j]
                f[sl, 0] += a00 * gx + a01 * gy
                f[sl, 1] += a10 * gx + a11 * gy


@nb.njit(cache=True)
def _scatter_3d(P, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, f):
    sy, sz = strides[1], strides[2]
    wx, dwx, wy, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    wz, dwz = np.empty(3), np.empty(3)
    A = np.empty((3, 3))
    for q in range(x.shape[0]):
        flat0 = base_node_3d(x, q, inv_dx, origin, sy, sz, wx, dwx, wy, dwy, wz, dwz)
        s = dt * vol0[q]
        for a in range(3):
            for b in range(3):
                A[a, b] = s * (
                    P[q, a, 0] * Fn[q, b, 0] + P[q, a, 1] * Fn[q, b, 1] + P[q, a, 2] * Fn[q, b, 2]
                )
        for k in range(3):
            for j in range(3):
                row = flat0 + k * sz + j * sy
                wyz, dyz, ydz = wy[j] * wz[k], dwy[j] * wz[k], wy[j] * dwz[k]
                for i in range(3):
                    sl = node_slot[row + i]
                    if sl < 0:
                        continue
                    gx, gy, gz = dwx[i] * wyz, wx[i] * dyz, wx[i] * ydz
                    for a in range(3):
                        f[sl, a] += A[a, 0] * gx + A[a, 1] * gy + A[a, 2] * gz


def scatter_stress(P, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, f):
    """f[slot(i)] += Δt V⁰_q P_q Fn_qᵀ ∇w_iq, summed over particles (ADD into ``f``,
    ``(slots, d)``), for the nodes i with a slot."""
    kernel = _scatter_2d if x.shape[1] == 2 else _scatter_3d
    kernel(P, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, f)
