"""P2G and G2P with APIC and quadratic B-splines (docs/method.md §1–2), 2D and 3D.

P2G (fused with the explicit internal force, docs/method.md §2):

    m_i   = Σ_q w_iq m_q
    p_i   = Σ_q w_iq m_q (v_q + C_q (x_i − x_q))  −  s Σ_q V⁰_q τ_q ∇w_iq

with ``s = Δt`` for the explicit step (so ``p_i = m_i v_i^n + Δt f_i``) and ``s = 0`` for a pure
momentum transfer; the implicit predictor's nodal volume Σ_q w_iq V⁰_q and previous-acceleration
momentum Σ_q w_iq m_q a_q come out of the same pass where asked for.

G2P:

    v_q = Σ_i w_iq v_i,   C_q = (4/Δx²) Σ_i w_iq v_i (x_i − x_q)ᵀ,
    F_q ← (I + Δt Σ_i v_i ⊗ ∇w_iq) F_q,   x_q ← x_q + Δt v_q,

and, where asked for, a second grid field at the particles (the implicit step's acceleration).
Optional outputs are ``None`` arguments, which numba prunes at compile time: the explicit
step's kernels do not pay for them.

Grid arrays are ghosted local blocks in C order ``[(z,) y, x, c]`` starting at global node
``origin`` (x, y[, z]). Every particle's stencil must lie inside the block: the caller keeps
particles on the rank owning their base node and the DMDA ghost width is 2.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pnetsim.assembly.bspline import axis_weights


@nb.njit(cache=True)
def _p2g_2d(
    x, v, C, mass, vol0, tau, stress_scale, inv_dx, origin, grid_m, grid_p, grid_vol, accel, grid_a
):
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
                if grid_vol is not None:  # pruned at compile time when None
                    grid_vol[oy + j, ox + i] += vol0[q] * w
                if grid_a is not None:
                    grid_a[oy + j, ox + i, 0] += w * (m * accel[q, 0])
                    grid_a[oy + j, ox + i, 1] += w * (m * accel[q, 1])


@nb.njit(cache=True)
def _p2g_3d(
    x, v, C, mass, vol0, tau, stress_scale, inv_dx, origin, grid_m, grid_p, grid_vol, accel, grid_a
):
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
                    if grid_vol is not None:  # pruned at compile time when None
                        grid_vol[oz + k, oy + j, ox + i] += vol0[q] * w
                    if grid_a is not None:
                        for a in range(3):
                            grid_a[oz + k, oy + j, ox + i, a] += w * (m * accel[q, a])
                    for a in range(3):
                        acc = v[q, a]
                        f = 0.0
                        for b in range(3):
                            acc += C[q, a, b] * dpos[b]
                            f += tau[q, a, b] * grad[b]
                        grid_p[oz + k, oy + j, ox + i, a] += mw * acc - s * f


@nb.njit(cache=True)
def _g2p_2d(grid_v, inv_dx, origin, dt, x, v, C, F, grid_a, accel):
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
        e0 = e1 = 0.0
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
                if grid_a is not None:  # pruned at compile time when None
                    e0 += w * grid_a[oy + j, ox + i, 0]
                    e1 += w * grid_a[oy + j, ox + i, 1]
        if grid_a is not None:
            accel[q, 0] = e0
            accel[q, 1] = e1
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
def _g2p_3d(grid_v, inv_dx, origin, dt, x, v, C, F, grid_a, accel):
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
        if grid_a is not None:  # pruned at compile time when None
            accel[q, :] = 0.0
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
                        if grid_a is not None:
                            accel[q, a] += w * grid_a[oz + k, oy + j, ox + i, a]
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
    grid_vol: np.ndarray | None = None,
    accel: np.ndarray | None = None,
    grid_a: np.ndarray | None = None,
) -> None:
    """Accumulate mass and (momentum − ``stress_scale`` · stress divergence) into the grid;
    in the same pass, where given, the nodal volume Σ_q w_iq V⁰_q into ``grid_vol`` and the
    momentum of a per-particle acceleration Σ_q w_iq m_q a_q (``accel``) into ``grid_a``
    (the implicit predictor's: one pass instead of three)."""
    kernel = _p2g_2d if x.shape[1] == 2 else _p2g_3d
    if (accel is None) != (grid_a is None):
        raise ValueError("p2g: accel and grid_a go together")
    kernel(
        x, v, C, mass, vol0, tau, stress_scale, inv_dx, origin, grid_m, grid_p, grid_vol, accel,
        grid_a,
    )  # fmt: skip


def g2p(
    grid_v: np.ndarray,
    inv_dx: float,
    origin: np.ndarray,
    dt: float,
    x: np.ndarray,
    v: np.ndarray,
    C: np.ndarray,
    F: np.ndarray,
    grid_a: np.ndarray | None = None,
    accel: np.ndarray | None = None,
) -> None:
    """Gather v, C; update F and x in place (docs/method.md §1 steps 3–4, before return map);
    in the same pass, where given, a second grid field at the particles' (old) positions,
    accel_q = Σ_i w_iq grid_a_i (the implicit step's solved acceleration)."""
    kernel = _g2p_2d if x.shape[1] == 2 else _g2p_3d
    if (grid_a is None) != (accel is None):
        raise ValueError("g2p: grid_a and accel go together")
    kernel(grid_v, inv_dx, origin, dt, x, v, C, F, grid_a, accel)
