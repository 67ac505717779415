"""P2G and G2P with APIC and quadratic B-splines (docs/method.md §1–2), 2D and 3D.

P2G (fused with the explicit internal force, docs/method.md §2):

    m_i   = Σ_q w_iq m_q
    p_i   = Σ_q w_iq m_q (v_q + C_q (x_i − x_q))  −  s Σ_q V⁰_q τ_q ∇w_iq

with ``s = Δt`` for the explicit step (so ``p_i = m_i v_i^n + Δt f_i``) and ``s = 0`` for a pure
momentum transfer.

G2P:

    v_q = Σ_i w_iq v_i,   C_q = (4/Δx²) Σ_i w_iq v_i (x_i − x_q)ᵀ,
    F_q ← (I + Δt Σ_i v_i ⊗ ∇w_iq) F_q,   x_q ← x_q + Δt v_q.

Grid arrays are ghosted local blocks in C order ``[(z,) y, x, c]`` starting at global node
``origin`` (x, y[, z]). Every particle's stencil must lie inside the block: the caller keeps
particles on the rank owning their base node and the DMDA ghost width is 2.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pnetsim.assembly.bspline import axis_weights


@nb.njit(cache=True)
def _p2g_2d(x, v, C, mass, vol0, tau, stress_scale, inv_dx, origin, grid_m, grid_p):
    dx = 1.0 / inv_dx
    wx = np.empty(3)
    wy = np.empty(3)
    dwx = np.empty(3)
    dwy = np.empty(3)
    for q in range(x.shape[0]):
        bx, rx = axis_weights(x[q, 0], inv_dx, wx, dwx)
        by, ry = axis_weights(x[q, 1], inv_dx, wy, dwy)
        m = mass[q]
        s = stress_scale * vol0[q]
        t00, t01, t10, t11 = s * tau[q, 0, 0], s * tau[q, 0, 1], s * tau[q, 1, 0], s * tau[q, 1, 1]
        c00, c01, c10, c11 = C[q, 0, 0], C[q, 0, 1], C[q, 1, 0], C[q, 1, 1]
        v0, v1 = v[q, 0], v[q, 1]
        ox = bx - origin[0]
        oy = by - origin[1]
        for j in range(3):
            yj = (j - ry) * dx
            for i in range(3):
                xi = (i - rx) * dx
                w = wx[i] * wy[j]
                gx = dwx[i] * wy[j]
                gy = wx[i] * dwy[j]
                mw = m * w
                grid_m[oy + j, ox + i] += mw
                grid_p[oy + j, ox + i, 0] += mw * (v0 + c00 * xi + c01 * yj) - (t00 * gx + t01 * gy)
                grid_p[oy + j, ox + i, 1] += mw * (v1 + c10 * xi + c11 * yj) - (t10 * gx + t11 * gy)


@nb.njit(cache=True)
def _p2g_3d(x, v, C, mass, vol0, tau, stress_scale, inv_dx, origin, grid_m, grid_p):
    dx = 1.0 / inv_dx
    wx = np.empty(3)
    wy = np.empty(3)
    wz = np.empty(3)
    dwx = np.empty(3)
    dwy = np.empty(3)
    dwz = np.empty(3)
    dpos = np.empty(3)
    grad = np.empty(3)
    for q in range(x.shape[0]):
        bx, rx = axis_weights(x[q, 0], inv_dx, wx, dwx)
        by, ry = axis_weights(x[q, 1], inv_dx, wy, dwy)
        bz, rz = axis_weights(x[q, 2], inv_dx, wz, dwz)
        m = mass[q]
        s = stress_scale * vol0[q]
        ox = bx - origin[0]
        oy = by - origin[1]
        oz = bz - origin[2]
        for k in range(3):
            dpos[2] = (k - rz) * dx
            for j in range(3):
                dpos[1] = (j - ry) * dx
                wyz = wy[j] * wz[k]
                for i in range(3):
                    dpos[0] = (i - rx) * dx
                    w = wx[i] * wyz
                    grad[0] = dwx[i] * wyz
                    grad[1] = wx[i] * dwy[j] * wz[k]
                    grad[2] = wx[i] * wy[j] * dwz[k]
                    mw = m * w
                    grid_m[oz + k, oy + j, ox + i] += mw
                    for a in range(3):
                        acc = v[q, a]
                        f = 0.0
                        for b in range(3):
                            acc += C[q, a, b] * dpos[b]
                            f += tau[q, a, b] * grad[b]
                        grid_p[oz + k, oy + j, ox + i, a] += mw * acc - s * f


@nb.njit(cache=True)
def _g2p_2d(grid_v, inv_dx, origin, dt, x, v, C, F):
    dx = 1.0 / inv_dx
    wx = np.empty(3)
    wy = np.empty(3)
    dwx = np.empty(3)
    dwy = np.empty(3)
    apic = 4.0 * inv_dx * inv_dx
    for q in range(x.shape[0]):
        bx, rx = axis_weights(x[q, 0], inv_dx, wx, dwx)
        by, ry = axis_weights(x[q, 1], inv_dx, wy, dwy)
        ox = bx - origin[0]
        oy = by - origin[1]
        v0 = v1 = 0.0
        b00 = b01 = b10 = b11 = 0.0
        g00 = g01 = g10 = g11 = 0.0
        for j in range(3):
            yj = (j - ry) * dx
            for i in range(3):
                xi = (i - rx) * dx
                w = wx[i] * wy[j]
                gx = dwx[i] * wy[j]
                gy = wx[i] * dwy[j]
                u0 = grid_v[oy + j, ox + i, 0]
                u1 = grid_v[oy + j, ox + i, 1]
                v0 += w * u0
                v1 += w * u1
                b00 += w * u0 * xi
                b01 += w * u0 * yj
                b10 += w * u1 * xi
                b11 += w * u1 * yj
                g00 += u0 * gx
                g01 += u0 * gy
                g10 += u1 * gx
                g11 += u1 * gy
        v[q, 0] = v0
        v[q, 1] = v1
        C[q, 0, 0] = apic * b00
        C[q, 0, 1] = apic * b01
        C[q, 1, 0] = apic * b10
        C[q, 1, 1] = apic * b11
        a00 = 1.0 + dt * g00
        a01 = dt * g01
        a10 = dt * g10
        a11 = 1.0 + dt * g11
        f00, f01, f10, f11 = F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        F[q, 0, 0] = a00 * f00 + a01 * f10
        F[q, 0, 1] = a00 * f01 + a01 * f11
        F[q, 1, 0] = a10 * f00 + a11 * f10
        F[q, 1, 1] = a10 * f01 + a11 * f11
        x[q, 0] += dt * v0
        x[q, 1] += dt * v1


@nb.njit(cache=True)
def _g2p_3d(grid_v, inv_dx, origin, dt, x, v, C, F):
    dx = 1.0 / inv_dx
    wx = np.empty(3)
    wy = np.empty(3)
    wz = np.empty(3)
    dwx = np.empty(3)
    dwy = np.empty(3)
    dwz = np.empty(3)
    dpos = np.empty(3)
    grad = np.empty(3)
    vq = np.empty(3)
    B = np.empty((3, 3))
    G = np.empty((3, 3))
    Fq = np.empty((3, 3))
    apic = 4.0 * inv_dx * inv_dx
    for q in range(x.shape[0]):
        bx, rx = axis_weights(x[q, 0], inv_dx, wx, dwx)
        by, ry = axis_weights(x[q, 1], inv_dx, wy, dwy)
        bz, rz = axis_weights(x[q, 2], inv_dx, wz, dwz)
        ox = bx - origin[0]
        oy = by - origin[1]
        oz = bz - origin[2]
        vq[:] = 0.0
        B[:, :] = 0.0
        G[:, :] = 0.0
        for k in range(3):
            dpos[2] = (k - rz) * dx
            for j in range(3):
                dpos[1] = (j - ry) * dx
                wyz = wy[j] * wz[k]
                for i in range(3):
                    dpos[0] = (i - rx) * dx
                    w = wx[i] * wyz
                    grad[0] = dwx[i] * wyz
                    grad[1] = wx[i] * dwy[j] * wz[k]
                    grad[2] = wx[i] * wy[j] * dwz[k]
                    for a in range(3):
                        u = grid_v[oz + k, oy + j, ox + i, a]
                        vq[a] += w * u
                        for b in range(3):
                            B[a, b] += w * u * dpos[b]
                            G[a, b] += u * grad[b]
        for a in range(3):
            v[q, a] = vq[a]
            x[q, a] += dt * vq[a]
            for b in range(3):
                C[q, a, b] = apic * B[a, b]
                Fq[a, b] = F[q, a, b]
        for a in range(3):
            for b in range(3):
                acc = Fq[a, b]
                for c in range(3):
                    acc += dt * G[a, c] * Fq[c, b]
                F[q, a, b] = acc


@nb.njit(cache=True)
def _weighted_2d(x, values, grid_s, inv_dx, origin, to_grid):
    """to_grid: grid_s[i] += Σ_q w_iq values_q; else values_q = Σ_i w_iq grid_s[i]."""
    wx, wy, dwx, dwy = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    k = values.shape[1]
    for q in range(x.shape[0]):
        ox = axis_weights(x[q, 0], inv_dx, wx, dwx)[0] - origin[0]
        oy = axis_weights(x[q, 1], inv_dx, wy, dwy)[0] - origin[1]
        if not to_grid:
            values[q, :] = 0.0
        for j in range(3):
            for i in range(3):
                w = wx[i] * wy[j]
                for c in range(k):
                    if to_grid:
                        grid_s[oy + j, ox + i, c] += w * values[q, c]
                    else:
                        values[q, c] += w * grid_s[oy + j, ox + i, c]


@nb.njit(cache=True)
def _weighted_3d(x, values, grid_s, inv_dx, origin, to_grid):
    """``_weighted_2d`` in 3D."""
    wx, wy, wz = np.empty(3), np.empty(3), np.empty(3)
    dwx, dwy, dwz = np.empty(3), np.empty(3), np.empty(3)
    k = values.shape[1]
    for q in range(x.shape[0]):
        ox = axis_weights(x[q, 0], inv_dx, wx, dwx)[0] - origin[0]
        oy = axis_weights(x[q, 1], inv_dx, wy, dwy)[0] - origin[1]
        oz = axis_weights(x[q, 2], inv_dx, wz, dwz)[0] - origin[2]
        if not to_grid:
            values[q, :] = 0.0
        for kk in range(3):
            for j in range(3):
                wyz = wy[j] * wz[kk]
                for i in range(3):
                    w = wx[i] * wyz
                    for c in range(k):
                        if to_grid:
                            grid_s[oz + kk, oy + j, ox + i, c] += w * values[q, c]
                        else:
                            values[q, c] += w * grid_s[oz + kk, oy + j, ox + i, c]


def p2g_values(
    x: np.ndarray, values: np.ndarray, inv_dx: float, origin: np.ndarray, grid_s: np.ndarray
) -> None:
    """grid_s[i] += Σ_q w_iq values_q: the B-spline splat of any per-particle quantity, e.g.
    the nodal volume Σ_q w_iq V⁰_q (``values`` ``(N,)``, ``grid_s`` one value per node) or a
    momentum Σ_q w_iq m_q u_q (``(N, k)``, ``grid_s`` ``[(z,) y, x, k]``)."""
    if values.ndim == 1:
        values, grid_s = values[:, None], grid_s[..., None]
    (_weighted_2d if x.shape[1] == 2 else _weighted_3d)(x, values, grid_s, inv_dx, origin, True)


def interpolate(
    grid_v: np.ndarray, inv_dx: float, origin: np.ndarray, x: np.ndarray, out: np.ndarray
) -> None:
    """out_q = Σ_i w_iq grid_v_i (``grid_v`` ``[(z,) y, x, k]``, ``out`` ``(N, k)``): a grid
    field at the particles, with the weights of G2P and nothing else."""
    (_weighted_2d if x.shape[1] == 2 else _weighted_3d)(x, out, grid_v, inv_dx, origin, False)


def p2g(
    x: np.ndarray,
    v: np.ndarray,
    C: np.ndarray,
    mass: np.ndarray,
    vol0: np.ndarray,
    tau: np.ndarray,
    stress_scale: float,
    inv_dx: float,
    origin: np.ndarray,
    grid_m: np.ndarray,
    grid_p: np.ndarray,
) -> None:
    """Accumulate mass and (momentum − ``stress_scale`` · stress divergence) into the grid."""
    kernel = _p2g_2d if x.shape[1] == 2 else _p2g_3d
    kernel(x, v, C, mass, vol0, tau, stress_scale, inv_dx, origin, grid_m, grid_p)


def g2p(
    grid_v: np.ndarray,
    inv_dx: float,
    origin: np.ndarray,
    dt: float,
    x: np.ndarray,
    v: np.ndarray,
    C: np.ndarray,
    F: np.ndarray,
) -> None:
    """Gather v, C; update F and x in place (docs/method.md §1 steps 3–4, before return map)."""
    kernel = _g2p_2d if x.shape[1] == 2 else _g2p_3d
    kernel(grid_v, inv_dx, origin, dt, x, v, C, F)
