"""P2G/G2P against the identities APIC with quadratic B-splines satisfies exactly.

Σ_i w_iq = 1, Σ_i w_iq (x_i − x_q) = 0, Σ_i w_iq (x_i − x_q)(x_i − x_q)ᵀ = Δx²/4 I, Σ_i ∇w_iq = 0,
Σ_i x_i ⊗ ∇w_iq = I: hence mass, linear and angular momentum are conserved (Jiang et al. 2015)
and affine velocity fields are reproduced.
"""

import numpy as np
import pytest

from pnetsim.assembly import g2p, p2g

DX = 1.0 / 16


def _particles(dim, n=200, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(4 * DX, 12 * DX, (n, dim))
    v = rng.normal(size=(n, dim))
    C = rng.normal(size=(n, dim, dim))
    m = rng.uniform(0.5, 2.0, n)
    vol = rng.uniform(0.5, 2.0, n) * DX**dim
    return x, v, C, m, vol


def _grids(dim):
    shape = (17,) * dim
    return np.zeros(shape), np.zeros((*shape, dim)), np.zeros(dim, np.int64)


def _node_positions(dim):
    axes = np.meshgrid(*[np.arange(17) * DX] * dim, indexing="ij")
    return np.stack(axes[::-1], axis=-1)  # [z, y, x, c] with c in x, y, z order


def _angular_momentum(x, v, m, C):
    """Σ m (x × v) + (Δx²/4) Σ m ε:C — the APIC particle angular momentum."""
    D = DX**2 / 4
    if x.shape[1] == 2:
        return np.sum(m * (x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0] + D * (C[:, 1, 0] - C[:, 0, 1])))
    eps_C = np.stack(
        [C[:, 2, 1] - C[:, 1, 2], C[:, 0, 2] - C[:, 2, 0], C[:, 1, 0] - C[:, 0, 1]], axis=1
    )
    return np.sum(m[:, None] * (np.cross(x, v) + D * eps_C), axis=0)


def _grid_angular_momentum(gm, gp, dim):
    xi = _node_positions(dim)
    if dim == 2:
        return np.sum(xi[..., 0] * gp[..., 1] - xi[..., 1] * gp[..., 0])
    return np.sum(np.cross(xi, gp), axis=tuple(range(dim)))


@pytest.mark.parametrize("dim", [2, 3])
def test_p2g_conserves_mass_momentum_and_angular_momentum(dim):
    x, v, C, m, vol = _particles(dim)
    gm, gp, origin = _grids(dim)
    p2g(x, v, C, m, vol, np.zeros((len(m), dim, dim)), 0.0, 1 / DX, origin, gm, gp)
    np.testing.assert_allclose(gm.sum(), m.sum(), rtol=1e-14)
    np.testing.assert_allclose(gp.reshape(-1, dim).sum(0), (m[:, None] * v).sum(0), rtol=1e-13)
    np.testing.assert_allclose(
        _grid_angular_momentum(gm, gp, dim), _angular_momentum(x, v, m, C), rtol=1e-12, atol=1e-12
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_internal_forces_sum_to_zero(dim):
    x, v, C, m, vol = _particles(dim)
    tau = np.random.default_rng(1).normal(size=(len(m), dim, dim))
    g0, p0, origin = _grids(dim)
    p2g(x, v, C, m, vol, tau, 0.0, 1 / DX, origin, g0, p0)
    g1, p1, _ = _grids(dim)
    p2g(x, v, C, m, vol, tau, 1.0, 1 / DX, origin, g1, p1)
    force = (p1 - p0).reshape(-1, dim)
    assert np.abs(force).max() > 0.01  # the stress did act
    np.testing.assert_allclose(force.sum(0), 0.0, atol=1e-10)


@pytest.mark.parametrize("dim", [2, 3])
def test_g2p_conserves_angular_momentum(dim):
    """Grid → particles with Δt = 0 keeps Σ m_i x_i × v_i (APIC)."""
    x, v, C, m, vol = _particles(dim)
    gm, gp, origin = _grids(dim)
    p2g(x, v, C, m, vol, np.zeros((len(m), dim, dim)), 0.0, 1 / DX, origin, gm, gp)
    gv = np.divide(gp, gm[..., None], out=np.zeros_like(gp), where=gm[..., None] > 0)
    L_grid = _grid_angular_momentum(gm, gv * gm[..., None], dim)
    F = np.broadcast_to(np.eye(dim), (len(m), dim, dim)).copy()
    g2p(gv, 1 / DX, origin, 0.0, x, v, C, F)
    np.testing.assert_allclose(_angular_momentum(x, v, m, C), L_grid, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_g2p_reproduces_affine_velocity(dim):
    """v(x) = A x + b on the nodes gives v_q = A x_q + b, C_q = A, F ← (I + Δt A) F."""
    rng = np.random.default_rng(2)
    A, b = rng.normal(size=(dim, dim)), rng.normal(size=dim)
    gv = _node_positions(dim) @ A.T + b
    x, v, C, m, _vol = _particles(dim, n=50)
    x0 = x.copy()
    F0 = np.broadcast_to(np.eye(dim), (len(m), dim, dim)) + 0.1 * rng.normal(
        size=(len(m), dim, dim)
    )
    F = F0.copy()
    dt = 1e-3
    g2p(gv, 1 / DX, np.zeros(dim, np.int64), dt, x, v, C, F)
    np.testing.assert_allclose(v, x0 @ A.T + b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(C, np.broadcast_to(A, C.shape), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(F, (np.eye(dim) + dt * A) @ F0, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(x, x0 + dt * v, rtol=1e-15)


def test_ghost_origin_shifts_indexing():
    """A block starting at global node (3, 2) holds the same values as the full grid."""
    x, v, C, m, vol = _particles(2)
    gm, gp, origin = _grids(2)
    p2g(x, v, C, m, vol, np.zeros((len(m), 2, 2)), 0.0, 1 / DX, origin, gm, gp)
    sub_m, sub_p = np.zeros((15, 14)), np.zeros((15, 14, 2))
    p2g(x, v, C, m, vol, np.zeros((len(m), 2, 2)), 0.0, 1 / DX, np.array([3, 2]), sub_m, sub_p)
    np.testing.assert_array_equal(sub_m, gm[2:, 3:])
    np.testing.assert_array_equal(sub_p, gp[2:, 3:])


@pytest.mark.parametrize("dim", [2, 3])
def test_p2g_extras_spread_volume_and_acceleration_with_the_mass_weights(dim):
    """p2g's optional outputs: Σ_q w_iq V⁰_q is the nodal mass of particles of mass V⁰_q, and
    Σ_q w_iq m_q a_q the momentum of velocities a_q at C = 0; the mass and momentum of the
    same pass are those of p2g without them."""
    x, v, C, m, vol = _particles(dim)
    a = np.random.default_rng(5).normal(size=v.shape)
    tau = np.random.default_rng(6).normal(size=C.shape)
    grid_m, grid_p, origin = _grids(dim)
    p2g(x, v, C, m, vol, tau, 1e-3, 1.0 / DX, origin, grid_m, grid_p)
    m2, p2, _ = _grids(dim)
    grid_vol, grid_a = np.zeros_like(grid_m), np.zeros_like(grid_p)
    p2g(x, v, C, m, vol, tau, 1e-3, 1.0 / DX, origin, m2, p2, grid_vol, a, grid_a)
    np.testing.assert_array_equal(m2, grid_m)
    np.testing.assert_array_equal(p2, grid_p)
    vol_as_mass, _, _ = _grids(dim)
    p2g(x, v, C, vol, vol, tau, 0.0, 1.0 / DX, origin, vol_as_mass, np.zeros_like(grid_p))
    np.testing.assert_allclose(grid_vol, vol_as_mass, rtol=1e-13, atol=0.0)
    assert np.isclose(grid_vol.sum(), vol.sum(), rtol=1e-13)
    _, a_momentum, _ = _grids(dim)
    p2g(x, a, 0 * C, m, vol, tau, 0.0, 1.0 / DX, origin, np.zeros_like(grid_m), a_momentum)
    np.testing.assert_allclose(grid_a, a_momentum, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="accel and grid_a"):
        p2g(x, v, C, m, vol, tau, 0.0, 1.0 / DX, origin, m2, p2, None, a, None)


@pytest.mark.parametrize("dim", [2, 3])
def test_g2p_second_field_is_its_velocity_interpolation_and_changes_nothing_else(dim):
    """g2p's optional field a: accel_q = Σ_i w_iq a_i at the old positions, exact for an affine
    a(x) = b + A x, and v, C, F, x as without it."""
    x, v, C, _, _ = _particles(dim)
    rng = np.random.default_rng(3)
    A, b = rng.normal(size=(dim, dim)), rng.normal(size=dim)
    grid_a = _node_positions(dim) @ A.T + b
    grid_v = _node_positions(dim) @ rng.normal(size=(dim, dim)).T
    origin, F0 = np.zeros(dim, np.int64), np.tile(np.eye(dim), (len(x), 1, 1))
    plain = [x.copy(), v.copy(), C.copy(), F0.copy()]
    g2p(grid_v, 1.0 / DX, origin, 1e-3, *plain)
    fused, accel = [x.copy(), v.copy(), C.copy(), F0.copy()], np.empty_like(v)
    g2p(grid_v, 1.0 / DX, origin, 1e-3, *fused, grid_a, accel)
    np.testing.assert_allclose(accel, x @ A.T + b, rtol=1e-12, atol=1e-12)
    for got, want in zip(fused, plain, strict=True):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="grid_a and accel"):
        g2p(grid_v, 1.0 / DX, origin, 1e-3, *fused, grid_a, None)
