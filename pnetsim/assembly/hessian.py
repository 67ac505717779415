"""Hessian of the incremental potential, accumulated per node pair (docs/method.md §3).

    H_{iγ, jδ} = M_i δ_ij δ_γδ + Δt² Σ_q V⁰_q Σ_{βε} A^q_{γβ, δε} b_{iqβ} b_{jqε},
    b_iq = (F^n_q)ᵀ ∇w_iq,   A^q = ∂²Ψ/∂F² (row-major: index a·d + b), SPD-projected.

Two nodes couple when they are at most 2 apart per axis (quadratic B-splines), so particles
accumulate straight into the matrix's COO value array, one d×d block per coupled node pair:
memory O(active nodes · 5^d), never O(particles × 3^{2d}) (a 3D particle couples 81×81 DOFs).
Offsets are numbered ``o = Σ_a (Δ_a + 2) 5^a`` (x fastest); ``o = (5^d − 1)/2`` is the
diagonal block.

Nodes are addressed by *slot*: the position of an active node among the active nodes of the
ghosted local block (flat C order). ``node_slot[flat]`` is −1 for inactive nodes. The pairs
of slot i are ``run_start[i] ≤ p < run_start[i + 1]`` (``pair_pattern`` order: offsets
ascending), and ``pair_local[i, o]`` is the pair's index in that run (−1: not a pair). The COO
entries are in row order: per slot, component γ, then the slot's pairs, then δ, so entry
``(i, l, γ, δ)`` is ``run_start[i]·d² + γ·n_i·d + l·d + δ`` with ``n_i`` the run's length.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pnetsim.assembly.stencil import particle_stencil


def n_offsets(dim: int) -> int:
    return 5**dim


def center_offset(dim: int) -> int:
    return (5**dim - 1) // 2


@nb.njit(cache=True, inline="always")
def _add_block(out, start, slot, lp, d, dd, blk, transposed):
    """out[entry(slot, lp, γ, δ)] += blk[γ, δ] (or blk[δ, γ]), row-order layout."""
    k0 = start[slot] * dd + lp * d
    row = (start[slot + 1] - start[slot]) * d
    for g in range(d):
        for h in range(d):
            out[k0 + g * row + h] += blk[h, g] if transposed else blk[g, h]


@nb.njit(cache=True, inline="always")
def _accumulate(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, local, start, out, d):
    """``accumulate_hessian`` for a literal ``d`` (inlined, so its small loops unroll)."""
    dd = d * d
    n_off = 5**d
    W = np.empty((3, 3))
    DW = np.empty((3, 3))
    idx = np.empty(27, np.int64)
    grad = np.empty((27, 3))
    loc = np.empty((27, 3), np.int64)
    B = np.empty((27, 3))
    T = np.empty((27, 3, 9))
    blk = np.empty((3, 3))
    for q in range(x.shape[0]):
        nn = particle_stencil(x, q, inv_dx, origin, strides, W, DW, idx, grad, loc)
        s = dt * dt * vol0[q]
        for n in range(nn):
            for b in range(d):
                acc = 0.0
                for a in range(d):
                    acc += Fn[q, a, b] * grad[n, a]
                B[n, b] = acc
            for g in range(d):
                for col in range(dd):
                    acc = 0.0
                    for b in range(d):
                        acc += Hq[q, g * d + b, col] * B[n, b]
                    T[n, g, col] = s * acc
        # Block (n, m) and, by symmetry, block (m, n) = (n, m)ᵀ: each pair computed once.
        for n in range(nn):
            sn = node_slot[idx[n]]
            for m in range(n, nn):
                sm = node_slot[idx[m]]
                if sn < 0 and sm < 0:  # zero weight and gradient: nothing to carry
                    continue
                o = 0
                p5 = 1
                for a in range(d):
                    o += (loc[m, a] - loc[n, a] + 2) * p5
                    p5 *= 5
                for g in range(d):
                    for h in range(d):
                        acc = 0.0
                        for e in range(d):
                            acc += T[n, g, h * d + e] * B[m, e]
                        blk[g, h] = acc
                if sn >= 0 and local[sn, o] >= 0:
                    _add_block(out, start, sn, local[sn, o], d, dd, blk, False)
                if m != n and sm >= 0 and local[sm, n_off - 1 - o] >= 0:
                    _add_block(out, start, sm, local[sm, n_off - 1 - o], d, dd, blk, True)


@nb.njit(cache=True)
def _accumulate_kernel(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, local, start, out):
    if x.shape[1] == 2:
        _accumulate(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, local, start, out, 2)
    else:
        _accumulate(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, local, start, out, 3)


def accumulate_hessian(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, local, start, out):
    """out[entry(i, j, γ, δ)] += Δt² V⁰_q Σ_{βε} Hq[q][γβ, δε] b_iβ b_jε over particles (COO
    value array in ``coo_indices`` order; ``local``/``start`` from ``pair_runs``)."""
    _accumulate_kernel(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, local, start, out)


@nb.njit(cache=True)
def pair_pattern(node_slot, shape_xyz):
    """All (slot_i, offset, slot_j) with both nodes active and inside the block."""
    d = shape_xyz.shape[0]
    nz = shape_xyz[2] if d == 3 else 1
    ny, nx = shape_xyz[1], shape_xyz[0]
    n_off = 5**d
    count = 0
    for pass_ in range(2):
        if pass_ == 1:
            pi = np.empty(count, np.int64)
            po = np.empty(count, np.int64)
            pj = np.empty(count, np.int64)
            count = 0
        for flat in range(node_slot.shape[0]):
            si = node_slot[flat]
            if si < 0:
                continue
            ix = flat % nx
            iy = (flat // nx) % ny
            iz = flat // (nx * ny)
            for o in range(n_off):
                dx_ = o % 5 - 2
                dy_ = (o // 5) % 5 - 2
                dz_ = o // 25 - 2 if d == 3 else 0
                jx, jy, jz = ix + dx_, iy + dy_, iz + dz_
                if jx < 0 or jx >= nx or jy < 0 or jy >= ny or jz < 0 or jz >= nz:
                    continue
                sj = node_slot[(jz * ny + jy) * nx + jx]
                if sj < 0:
                    continue
                if pass_ == 1:
                    pi[count] = si
                    po[count] = o
                    pj[count] = sj
                count += 1
    return pi, po, pj


@nb.njit(cache=True)
def pair_runs(pi, po, n_slots, n_off):
    """(run_start (n_slots + 1), pair_local (n_slots, n_off) int32) of the pairs ``pi, po``
    (grouped by slot, as ``pair_pattern`` emits them)."""
    start = np.zeros(n_slots + 1, np.int64)
    local = np.full((n_slots, n_off), -1, np.int32)
    for p in range(pi.shape[0]):
        start[pi[p] + 1] += 1
    for i in range(n_slots):
        start[i + 1] += start[i]
    for p in range(pi.shape[0]):
        local[pi[p], po[p]] = p - start[pi[p]]
    return start, local


@nb.njit(cache=True)
def coo_indices(slot_global, start, pj, d, rows, cols):
    """Global row and column of every COO entry (row order, see the module doc). Rows come
    out sorted, and columns within a row wherever the slots of a block are numbered in global
    order (serial runs, owned nodes): PETSc's COO preallocation then sorts almost nothing
    (``bench/assembly_bench.py`` times both orders)."""
    k = 0
    for i in range(start.shape[0] - 1):
        ri = slot_global[i] * d
        for g in range(d):
            for p in range(start[i], start[i + 1]):
                cj = slot_global[pj[p]] * d
                for h in range(d):
                    rows[k] = ri + g
                    cols[k] = cj + h
                    k += 1


@nb.njit(cache=True)
def constrain_values(values, start, po, pj, center, fixed, mass, owned, d):
    """Finish the accumulated COO values in place: H ← M + H with identity rows and columns on
    constrained components (``fixed[slot, c]``: Dirichlet walls, active separating walls), so
    H stays SPD with the layout unchanged; the mass diagonal is added once, by the rank
    owning the node."""
    k = 0
    for i in range(start.shape[0] - 1):
        for g in range(d):
            for p in range(start[i], start[i + 1]):
                j = pj[p]
                diag = po[p] == center and owned[i]
                for h in range(d):
                    if fixed[i, g] or fixed[j, h]:
                        values[k] = 0.0
                    if diag and g == h:
                        values[k] = 1.0 if fixed[i, g] else values[k] + mass[i]
                    k += 1
