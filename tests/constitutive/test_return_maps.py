"""Return mappings Z: consistency, idempotence, elastic region, frame indifference, tips, and
G(F) = τ(Z(F)) F⁻ᵀ against slow per-sample references written from the papers' formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cm_helpers import (
    SOFTENING,
    initial_states,
    mixed_deformations,
    plastic_models,
    rotations,
    stress_scale,
)
from hypothesis import given, settings
from hypothesis import strategies as st

NAMES = list(plastic_models(2))
N = 200


def apply(model, F: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Z, s = F.copy(), state.copy()
    model.return_map(Z, s)
    return Z, s


def setup(name: str, d: int, seed: int = 0):
    model = plastic_models(d)[name]
    rng = np.random.default_rng(seed)
    F = mixed_deformations(model, rng, N, d)
    state = initial_states(model, N, rng)
    return model, F, state


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_samples_cover_both_regions(d: int, name: str) -> None:
    model, F, state = setup(name, d)
    y = model.yield_function(F, state)
    assert 0.1 < np.mean(y > 0) < 0.95, np.mean(y > 0)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_consistency_and_idempotence(d: int, name: str) -> None:
    model, F, state = setup(name, d)
    Z, s = apply(model, F, state)
    tol = 1e-9 * stress_scale(model)
    y_state = state if name in SOFTENING else s
    assert np.all(model.yield_function(Z, y_state) <= tol)
    if name in SOFTENING:
        return
    Z2, s2 = apply(model, Z, s)
    assert np.allclose(Z2, Z, rtol=0, atol=1e-12)
    assert np.allclose(s2, s, rtol=0, atol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_elastic_region_is_fixed(d: int, name: str) -> None:
    model, F, state = setup(name, d)
    inside = model.yield_function(F, state) <= 0
    Z, _ = apply(model, F[inside], state[inside])
    assert inside.sum() > 10
    assert np.array_equal(Z, F[inside])


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_objectivity_and_isotropy(d: int, name: str, seed: int) -> None:
    model, F, state = setup(name, d, seed)
    rng = np.random.default_rng(seed + 1)
    R, Q = rotations(rng, N, d), rotations(rng, N, d)
    Z, s = apply(model, F, state)
    ZR, sR = apply(model, R @ F, state)
    ZQ, sQ = apply(model, F @ Q, state)
    assert np.allclose(ZR, R @ Z, rtol=0, atol=1e-11)
    assert np.allclose(ZQ, Z @ Q, rtol=0, atol=1e-11)
    assert np.allclose(sR, s, rtol=0, atol=1e-11) and np.allclose(sQ, s, rtol=0, atol=1e-11)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", ["vm", "vm_hardening", "learned_vm"])
def test_von_mises_preserves_volume(d: int, name: str) -> None:
    model, F, state = setup(name, d)
    Z, s = apply(model, F, state)
    assert np.allclose(np.linalg.det(Z), np.linalg.det(F), rtol=1e-12, atol=0)
    assert np.all(s[:, 1] >= state[:, 1])


@pytest.mark.parametrize("d", [2, 3])
def test_drucker_prager_tension_tip(d: int) -> None:
    models = plastic_models(d)
    for name in ("dp", "dp_cohesion", "dp_volume"):
        model = models[name]
        rng = np.random.default_rng(5)
        F = rotations(rng, 20, d) * np.exp(rng.uniform(0.02, 0.1, (20, d)))[:, None, :]
        state = np.zeros((20, 2))
        Z, s = apply(model, F, state)
        c = model.cohesion
        assert np.allclose(np.linalg.svd(Z, compute_uv=False), math.exp(c), rtol=1e-13)
        eps = np.log(np.linalg.svd(F, compute_uv=False)) - c
        expect = model.volume_correction * eps.sum(axis=1)
        assert np.allclose(s[:, 0], expect, rtol=0, atol=1e-13)
        assert np.allclose(s[:, 1], np.linalg.norm(eps, axis=1), rtol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_drucker_prager_volume_credit_is_consumed(d: int) -> None:
    """log J_p > 0 (stored dilation) absorbs a compression smaller than it: back to the tip."""
    model = plastic_models(d)["dp_volume"]
    F = np.exp(-0.01) * np.eye(d)[None]
    Z, s = apply(model, F, np.array([[0.05, 0.0]]))
    assert np.allclose(Z, np.eye(d)) and np.isclose(s[0, 0], 0.05 - 0.01 * d)
    # A larger compression uses it up: log J_p resets and the particle is compressed elastically.
    Z, s = apply(model, np.exp(-0.1) * np.eye(d)[None], np.array([[0.05, 0.0]]))
    assert np.allclose(Z, np.exp(-0.1) * np.eye(d)) and s[0, 0] == 0.0


@pytest.mark.parametrize("d", [2, 3])
def test_cam_clay_tips(d: int) -> None:
    model = plastic_models(d)["cc_hardening"]
    kappa, beta = model.kappa, model.beta
    ljp = -0.05
    p0 = model.consolidation_pressure(np.array([ljp]))[0]
    for J, p_tip, J_tip in (
        (0.6, p0, math.sqrt(1 - 2 * p0 / kappa)),  # compression beyond p0
        (1.2, -beta * p0, math.sqrt(1 + 2 * beta * p0 / kappa)),  # tension beyond -β p0
    ):
        rng = np.random.default_rng(6)
        dev = rng.normal(0, 0.02, (10, d))
        dev -= dev.mean(axis=1, keepdims=True)
        sig = J ** (1 / d) * np.exp(dev)
        F = (rotations(rng, 10, d) * sig[:, None, :]) @ rotations(rng, 10, d).transpose(0, 2, 1)
        Z, s = apply(model, F, np.full((10, 2), [ljp, 0.0]))
        assert np.allclose(np.linalg.svd(Z, compute_uv=False), J_tip ** (1 / d), rtol=1e-13)
        assert np.allclose(model.pressure(Z), p_tip, rtol=1e-10)
        assert np.allclose(s[:, 0], ljp + np.log(J / J_tip), rtol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_cam_clay_leaves_exactly_the_states_inside_its_surface(d: int) -> None:
    """The kernel decides "inside" from the invariants of F Fᵀ, without an SVD: F and h stay
    bitwise where the (SVD-based) yield function is negative, move where it is positive, and
    inverted F take the SVD path (J_MIN)."""
    model = plastic_models(d)["cc_hardening"]
    rng = np.random.default_rng(11)
    F = mixed_deformations(model, rng, 4000, d)
    F[:20] *= -1.0 if d == 3 else np.array([[-1.0, 0.0], [0.0, 1.0]])  # det F < 0
    state = initial_states(model, F.shape[0], rng)
    y = model.yield_function(F, state)
    Z, s = apply(model, F, state)
    kept = np.all(Z == F, axis=(1, 2)) & np.all(s == state, axis=1)
    scale = np.abs(y[20:]).max()  # the inverted rows sit far outside
    inside, outside = y < -1e-9 * scale, y > 1e-9 * scale
    assert inside[20:].sum() > 500 and outside[20:].sum() > 500  # both sides sampled
    assert kept[inside].all() and not kept[outside].any()


# --------------------------------------------------------------------------- references


def ref_svd(F: np.ndarray):
    U, s, Vt = np.linalg.svd(F)
    if np.linalg.det(U) < 0:
        U[:, -1] *= -1
        s[-1] *= -1
    if np.linalg.det(Vt) < 0:
        Vt[-1] *= -1
        s[-1] *= -1
    return U, s, Vt.T


def ref_alpha(phi: float) -> float:
    sp = math.sin(math.radians(phi))
    return math.sqrt(2 / 3) * 2 * sp / (3 - sp)


def ref_dp(m, s, state):
    """Klar et al. 2016 Alg. 2 with docs/method.md §6's volume correction."""
    d = len(s)
    eps = np.log(np.maximum(s, 1e-6)) - m.cohesion
    tr = eps.sum()
    t = tr + state[0] if m.volume_correction > 0 else tr
    phi = m.friction_angle
    if m.friction_hardening is not None:
        h0, h1, h2, h3 = m.friction_hardening
        phi = h0 + (h1 * state[1] - h3) * math.exp(-h2 * state[1])
    if t > 0:
        return np.full(d, math.exp(m.cohesion))
    dev = eps - tr / d
    dg = np.linalg.norm(dev) + (d * m.lam + 2 * m.mu) / (2 * m.mu) * t * ref_alpha(phi)
    if dg <= 0:
        return s
    return np.exp(eps - dg * dev / np.linalg.norm(dev) + m.cohesion)


def ref_vm(m, s, state):
    d = len(s)
    eps = np.log(s)
    dev = eps - eps.mean()
    sy = m.yield_stress + m.hardening_modulus * state[1]
    # Solve 2μ(‖ε̂‖ − δγ) = sqrt(2/3)(σ_Y + ξ δγ) for δγ.
    dg = (2 * m.mu * np.linalg.norm(dev) - math.sqrt(2 / 3) * sy) / (
        2 * m.mu + math.sqrt(2 / 3) * m.hardening_modulus
    )
    del d
    return s if dg <= 0 else np.exp(eps - dg * dev / np.linalg.norm(dev))


def ref_cc(m, s, state):
    d = len(s)
    J = np.prod(s)
    kappa, mu, beta = m.kappa, m.mu, m.beta
    p0 = kappa * (1e-5 + math.sinh(m.xi * max(-state[0], 0)))
    p = -kappa / 2 * (J**2 - 1)
    if p > p0:
        return np.full(d, math.sqrt(1 - 2 * p0 / kappa) ** (1 / d))
    if p < -beta * p0:
        return np.full(d, math.sqrt(1 + 2 * beta * p0 / kappa) ** (1 / d))
    bbar = J ** (-2 / d) * s**2
    shat = mu * (bbar - bbar.mean())
    y = (6 - d) / 2 * (1 + 2 * beta) * shat @ shat + m.M**2 * (p + beta * p0) * (p - p0)
    if y <= 0:
        return s
    # New isochoric b̄ = c 1 + t dev b̄ with det = 1 and ‖ŝ_new‖ on the surface (J fixed).
    t = math.sqrt(-(m.M**2) * (p + beta * p0) * (p - p0) / ((6 - d) / 2 * (1 + 2 * beta))) / (
        np.linalg.norm(shat)
    )
    lo, hi = 0.0, 10.0
    for _ in range(200):
        c = 0.5 * (lo + hi)
        lo, hi = (c, hi) if np.prod(c + t * (bbar - bbar.mean())) < 1 else (lo, c)
    return J ** (1 / d) * np.sqrt(c + t * (bbar - bbar.mean()))


def ref_learned(m, s, state):
    tau = m.mu * (s**2 - 1) + m.lam * math.log(np.prod(s))
    if np.linalg.norm(tau - tau.mean()) - math.sqrt(2 / 3) * m.yield_stress <= 0:
        return s
    eps = np.log(s)
    dev = eps - eps.mean()
    n = dev / np.linalg.norm(dev)

    def y(g):
        b = np.exp(2 * (eps - g * n))
        return m.mu * np.linalg.norm(b - b.mean()) - math.sqrt(2 / 3) * m.yield_stress

    lo, hi = 0.0, np.linalg.norm(dev)
    for _ in range(200):
        g = 0.5 * (lo + hi)
        lo, hi = (g, hi) if y(g) > 0 else (lo, g)
    return np.exp(eps - g * n)


def ref_tau(m, F):
    U, s, _ = ref_svd(F)
    if m.elasticity == "stvk_hencky":
        eps = np.log(s)
        return U @ np.diag(2 * m.mu * eps + m.lam * eps.sum()) @ U.T
    J = np.linalg.det(F)
    b = F @ F.T
    d = len(s)
    if m.elasticity == "neo_hookean":
        return m.mu * (b - np.eye(d)) + m.lam * math.log(J) * np.eye(d)
    return m.mu * J ** (-2 / d) * (b - np.trace(b) / d * np.eye(d)) + m.kappa / 2 * (
        J**2 - 1
    ) * np.eye(d)


REFERENCE = {"DruckerPrager": ref_dp, "VonMises": ref_vm, "CamClay": ref_cc}


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_target_stress_against_reference(d: int, name: str) -> None:
    model, F, state = setup(name, d, seed=7)
    F, state = F[:60], state[:60]
    ref = REFERENCE.get(type(model).__name__, ref_learned)
    G = model.target_stress(F, state)
    for q in range(F.shape[0]):
        U, s, V = ref_svd(F[q])
        Z = U @ np.diag(ref(model, s, state[q])) @ V.T
        G_ref = ref_tau(model, Z) @ np.linalg.inv(F[q]).T
        assert np.allclose(G[q], G_ref, rtol=0, atol=1e-8 * model.E), (q, G[q], G_ref)


def test_learned_von_mises_uses_and_clips_the_callable() -> None:
    from pnetsim.constitutive import LearnedVonMises

    d = 3
    calls = []

    def net(sigma: np.ndarray) -> np.ndarray:
        calls.append(sigma.shape)
        return np.full(sigma.shape[0], 10.0)  # far too large: must be clipped to ‖ε̂‖

    model = LearnedVonMises(1e4, 0.3, 1.0, d, yield_stress=200.0, delta_gamma=net)
    rng = np.random.default_rng(8)
    F = mixed_deformations(model, rng, 50, d)
    state = np.zeros((50, 2))
    plastic = model.yield_function(F, state) > 0
    Z, s = apply(model, F, state)
    assert calls == [(int(plastic.sum()), d)]
    # δγ = ‖ε̂‖ takes the strain to its volumetric part: Z is isotropic with det F kept.
    sig = np.linalg.svd(Z[plastic], compute_uv=False)
    J = np.linalg.det(F[plastic])
    assert np.allclose(sig, J[:, None] ** (1 / d), rtol=1e-12)
    assert np.array_equal(Z[~plastic], F[~plastic]) and np.all(s[~plastic] == 0)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_tau_out_is_stress_of_the_mapped_state(d: int, name: str) -> None:
    model, F, state = setup(name, d, seed=11)
    Z, s = F.copy(), state.copy()
    tau = np.full_like(F, np.nan)
    model.return_map(Z, s, tau_out=tau)
    Z_ref, s_ref = apply(model, F, state)
    assert np.array_equal(Z, Z_ref) and np.array_equal(s, s_ref)
    assert np.allclose(tau, model.kirchhoff(Z), rtol=0, atol=1e-10 * model.E)
