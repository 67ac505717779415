"""The implicit solver's F(v) gather and stress scatter (``ParticleStencils``) against the
formulas, evaluated node by node through ``assembly.stencil.particle_stencil``:

    F_q(v) = (I + Δt Σ_i v_i ⊗ ∇w_iq) F^n_q,   f_i = Δt Σ_q V⁰_q P_q (F^n_q)ᵀ ∇w_iq,

with v_i the slot's value where node i has a slot and the light velocity elsewhere, and the
scatter the transpose of the gather's linear part.
"""

import numpy as np
import pytest

from pnetsim.assembly.deformation import ParticleStencils
from pnetsim.assembly.stencil import block_strides, particle_stencil

DX = 1.0 / 16
DT = 1e-3


def _setup(dim: int, n: int = 60, seed: int = 0):
    """A ghosted block at origin (2, …) of 11 nodes per axis, a third of its nodes without a
    slot (light velocities there), particles whose stencils lie inside it."""
    rng = np.random.default_rng(seed)
    shape = (11,) * dim
    origin = np.full(dim, 2, np.int64)
    strides = block_strides(shape)
    n_nodes = int(np.prod(shape))
    has_slot = rng.random(n_nodes) < 2 / 3
    node_slot = np.full(n_nodes, -1, np.int64)
    node_slot[has_slot] = rng.permutation(int(has_slot.sum()))
    light = np.where(has_slot[:, None], 0.0, rng.normal(size=(n_nodes, dim)))
    u = rng.normal(size=(int(has_slot.sum()), dim))
    x = rng.uniform(5 * DX, 10 * DX, (n, dim))
    Fn = np.eye(dim) + 0.1 * rng.normal(size=(n, dim, dim))
    stencils = ParticleStencils(x, 1 / DX, origin, strides, node_slot, light)
    return stencils, u, Fn, rng


def _nodes(st: ParticleStencils, q: int):
    """(flat index, ∇w) of particle ``q``'s 3^d nodes, one by one."""
    d = st.dim
    idx, grad = np.empty(3**d, np.int64), np.empty((3**d, d))
    W, DW, loc = np.empty((3, 3)), np.empty((3, 3)), np.empty((3**d, d), np.int64)
    particle_stencil(st.x, q, st.inv_dx, st.origin, st.strides, W, DW, idx, grad, loc)
    return idx, grad


@pytest.mark.parametrize("dim", [2, 3])
def test_the_gather_is_the_velocity_gradient_update_with_light_nodes(dim):
    st, u, Fn, _ = _setup(dim)
    F = np.empty_like(Fn)
    st.gather(u, DT, Fn, F)
    for q in range(Fn.shape[0]):
        idx, grad = _nodes(st, q)
        slot = st.node_slot[idx]
        v = np.where(slot[:, None] >= 0, u[slot], st.light[idx])
        expected = (np.eye(dim) + DT * np.einsum("ka,kb->ab", v, grad)) @ Fn[q]
        np.testing.assert_allclose(F[q], expected, rtol=0, atol=1e-14)
    # the light nodes matter: without their velocities F differs
    st.light[:] = 0.0
    F0 = np.empty_like(Fn)
    ParticleStencils(st.x, st.inv_dx, st.origin, st.strides, st.node_slot, st.light).gather(
        u, DT, Fn, F0
    )
    assert np.abs(F0 - F).max() > 1e-4


@pytest.mark.parametrize("dim", [2, 3])
def test_the_scatter_is_the_transpose_of_the_gather(dim):
    """Σ_i f_i · u_i = Σ_q V⁰_q P_q : (F_q(u) − F^n_q) for the slots' u, light velocities 0."""
    st, u, Fn, rng = _setup(dim)
    st = ParticleStencils(st.x, st.inv_dx, st.origin, st.strides, st.node_slot, 0 * st.light)
    P = rng.normal(size=Fn.shape)
    vol0 = rng.uniform(0.5, 2.0, Fn.shape[0]) * DX**dim
    f = np.zeros_like(u)
    st.scatter(P, Fn, vol0, DT, f)
    F = np.empty_like(Fn)
    st.gather(u, DT, Fn, F)
    lhs = np.sum(f * u)
    rhs = np.sum(vol0[:, None, None] * P * (F - Fn))
    assert abs(lhs - rhs) <= 1e-12 * abs(rhs)
    # node by node: f_i = Δt Σ_q V⁰_q P_q Fnᵀ ∇w_iq at the slots, nothing elsewhere
    expected = np.zeros_like(u)
    for q in range(Fn.shape[0]):
        idx, grad = _nodes(st, q)
        slot = st.node_slot[idx]
        force = DT * vol0[q] * grad @ (P[q] @ Fn[q].T).T
        np.add.at(expected, slot[slot >= 0], force[slot >= 0])
    np.testing.assert_allclose(f, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
