"""Hessian of the incremental potential, accumulated per node pair (docs/method.md §3).

    H_{iγ, jδ} = M_i δ_ij δ_γδ + Δt² Σ_q V⁰_q Σ_{βε} A^q_{γβ, δε} b_{iqβ} b_{jqε},
    b_iq = (F^n_q)ᵀ ∇w_iq,   A^q = ∂²Ψ/∂F² (row-major: index a·d + b), SPD-projected.

Two nodes couple when they are at most 2 apart per axis (quadratic B-splines), so the Hessian
is stored as one d×d block per (node, offset) with 5^d offsets: memory O(active nodes), never
O(particles × 3^{2d}) (a 3D particle couples 81×81 DOFs). Offsets are numbered
``o = Σ_a (Δ_a + 2) 5^a`` (x fastest); ``o = (5^d − 1)/2`` is the diagonal block.

Nodes are addressed by *slot*: the position of an active node among the active nodes of the
ghosted local block (flat C order). ``node_slot[flat]`` is −1 for inactive nodes.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pnetsim.assembly.stencil import particle_stencil


def n_offsets(dim: int) -> int:
    return 5**dim


def center_offset(dim: int) -> int:
    return (5**dim - 1) // 2


@nb.njit(cache=True)
def _accumulate_2d(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, blocks):
    """``accumulate_blocks`` with d = 2 known to the compiler (its loops unroll)."""
    d = 2
    dd = 4
    W = np.empty((3, 3))
    DW = np.empty((3, 3))
    idx = np.empty(27, np.int64)
    grad = np.empty((27, 3))
    loc = np.empty((27, 3), np.int64)
    B = np.empty((27, 3))
    T = np.empty((27, 3, 9))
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
        for n in range(nn):
            slot = node_slot[idx[n]]
            if slot < 0:  # zero weight and gradient: the node carries nothing
                continue
            for m in range(nn):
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
                        blocks[slot, o, g, h] += acc


@nb.njit(cache=True)
def _accumulate_3d(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, blocks):
    """``accumulate_blocks`` with d = 3 known to the compiler."""
    d = 3
    dd = 9
    W = np.empty((3, 3))
    DW = np.empty((3, 3))
    idx = np.empty(27, np.int64)
    grad = np.empty((27, 3))
    loc = np.empty((27, 3), np.int64)
    B = np.empty((27, 3))
    T = np.empty((27, 3, 9))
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
        for n in range(nn):
            slot = node_slot[idx[n]]
            if slot < 0:  # zero weight and gradient: the node carries nothing
                continue
            for m in range(nn):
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
                        blocks[slot, o, g, h] += acc


def accumulate_blocks(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, blocks):
    """blocks[slot(i), o(i→j)] += Δt² V⁰_q Σ_{βε} Hq[q][γβ, δε] b_iβ b_jε over particles."""
    kernel = _accumulate_2d if x.shape[1] == 2 else _accumulate_3d
    kernel(Hq, Fn, vol0, dt, x, inv_dx, origin, strides, node_slot, blocks)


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
def coo_indices(slot_global, pi, pj, d, rows, cols):
    """Global row and column of every COO entry, in ``coo_values``' order: per run of pairs
    with the same ``slot_i`` (``pair_pattern`` emits them together, ``slot_j`` ascending), γ,
    then the run's pairs, then δ: ``rows = slot_global[pi]·d + γ``, ``cols = slot_global[pj]·d
    + δ``. Rows come out sorted, and columns within a row wherever the slots of a block are
    numbered in global order (serial runs, owned nodes): PETSc's COO preallocation then
    sorts almost nothing (3.7x faster than pair-major order on a 3D pattern)."""
    k = 0
    start = 0
    n = pi.shape[0]
    while start < n:
        end = start
        while end < n and pi[end] == pi[start]:
            end += 1
        ri = slot_global[pi[start]] * d
        for g in range(d):
            for p in range(start, end):
                cj = slot_global[pj[p]] * d
                for h in range(d):
                    rows[k] = ri + g
                    cols[k] = cj + h
                    k += 1
        start = end


@nb.njit(cache=True)
def coo_values(blocks, pi, po, pj, center, fixed, mass, owned, out):
    """COO values of H in ``coo_indices``' order.

    Constrained components (``fixed[slot, c]``: Dirichlet walls, active separating walls)
    get identity rows and columns, so H stays SPD with the layout unchanged; the mass
    diagonal is added once, by the rank owning the node.
    """
    d = blocks.shape[2]
    k = 0
    start = 0
    n = pi.shape[0]
    while start < n:
        end = start
        while end < n and pi[end] == pi[start]:
            end += 1
        i = pi[start]
        for g in range(d):
            for p in range(start, end):
                o, j = po[p], pj[p]
                diag = o == center and owned[i]
                for h in range(d):
                    v = blocks[i, o, g, h]
                    if fixed[i, g] or fixed[j, h]:
                        v = 0.0
                    if diag and g == h:
                        v = 1.0 if fixed[i, g] else v + mass[i]
                    out[k] = v
                    k += 1
        start = end
