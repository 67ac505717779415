"""VonMises.condensed_*: the one-step potential W of the radial return (energy = "condensed").

∂W/∂F must be the return-mapped stress G(F) (finite differences of W), its Hessian the
consistent tangent (finite differences of G), W objective and isotropic, and elastic
(= StVK-Hencky) inside the yield surface.
"""

from __future__ import annotations

import numpy as np
import pytest
from cm_helpers import NU, RHO, E, deformations, rotations

from pnetsim.constitutive import PLASTIC_STRAIN, StVKHencky, VonMises
from pnetsim.constitutive.model import piola_from_kirchhoff

YIELD = 0.02 * E  # yields at a deviatoric log strain of about 0.02 (2μ ≈ 0.77 E)


def model(d: int, hardening: float) -> VonMises:
    return VonMises(E, NU, RHO, d, yield_stress=YIELD, hardening_modulus=hardening)


def batch(d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Deformations from inside the yield surface to far beyond it; random hardening state."""
    rng = np.random.default_rng(seed + d)
    F = np.concatenate(
        [deformations(rng, 20, d, spread=0.005), deformations(rng, 60, d, spread=0.3)]
    )
    state = np.zeros((F.shape[0], 2))
    state[:, PLASTIC_STRAIN] = rng.uniform(0.0, 0.1, F.shape[0])
    return np.ascontiguousarray(F), state


def fd_of(fn, F: np.ndarray, h: float) -> np.ndarray:
    """Central differences of fn over the entries of F: out[..., (a, b)] ≈ ∂fn/∂F_ab."""
    n, d = F.shape[0], F.shape[1]
    cols = []
    for a in range(d):
        for b in range(d):
            Fp, Fm = F.copy(), F.copy()
            Fp[:, a, b] += h
            Fm[:, a, b] -= h
            cols.append(((fn(Fp) - fn(Fm)) / (2 * h)).reshape(n, -1))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("hardening", [0.0, 0.5 * E])
def test_gradient_is_return_mapped_stress(d: int, hardening: float) -> None:
    m = model(d, hardening)
    F, state = batch(d)
    P = m.condensed_stress(F, state)
    Z, tau = F.copy(), np.empty_like(F)
    m.return_map(Z, state.copy(), tau_out=tau)
    assert np.array_equal(P, piola_from_kirchhoff(tau, F))  # G(F), inputs untouched
    assert (m.yield_function(F, state) > 0).mean() > 0.5  # mostly beyond the surface
    gfd = fd_of(lambda G: m.condensed_energy(G, state), F, 1e-6)[:, 0, :]
    scale = np.abs(P).max(axis=(1, 2))[:, None]
    assert np.max(np.abs(gfd - P.reshape(F.shape[0], -1)) / scale) < 1e-7


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("hardening", [0.0, 0.5 * E])
def test_hessian_is_consistent_tangent(d: int, hardening: float) -> None:
    m = model(d, hardening)
    F, state = batch(d, seed=5)
    H = m.condensed_hessian(F, state, project=False)
    Hfd = fd_of(lambda G: m.condensed_stress(G, state), F, 1e-7)
    scale = np.abs(H).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(H - Hfd) / scale) < 1e-6
    assert np.array_equal(H, H.transpose(0, 2, 1))
    Hp = m.condensed_hessian(F, state)
    assert np.linalg.eigvalsh(Hp).min() >= -1e-12 * np.abs(Hp).max()
    w = np.linalg.eigvalsh(H)
    assert np.allclose(np.linalg.eigvalsh(Hp), np.maximum(w, 0.0), atol=1e-9 * np.abs(H).max())


def hencky_stress(F: np.ndarray, mu: float, lam: float) -> np.ndarray:
    """StVK-Hencky's P(F) with Lamé parameters (μ, λ): one model per call."""
    E_ = mu * (3.0 * lam + 2.0 * mu) / (lam + mu)
    return StVKHencky(E_, lam / (2.0 * (lam + mu)), RHO, F.shape[1]).first_piola(F)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("hardening", [0.0, 0.5 * E])
def test_secant_tangent_is_hencky_with_the_secant_moduli(d: int, hardening: float) -> None:
    """Beyond the yield radius the secant tangent is the derivative of Hencky's stress with
    μ' = μβ, λ' = λ + 2μ(1 − β)/d, β = g(s)/s frozen at F (which gives G(F) there); inside,
    the consistent tangent. It drops exactly the rank-one term 2μ(k − β) e eᵀ/s² of the
    consistent tangent: it differs from it on every plastic particle."""
    m = model(d, hardening)
    F, state = batch(d, seed=7)
    H = m.condensed_hessian(F, state, project=False, tangent="secant")
    Hc = m.condensed_hessian(F, state, project=False)
    beyond = m.yield_function(F, state) > 0
    assert 10 <= beyond.sum() < F.shape[0]
    assert np.array_equal(H[~beyond], Hc[~beyond])
    mu, lam = m.mu, m.lam
    r, k = m._radial_constants(state)
    logs = np.log(np.abs(np.linalg.svd(F, compute_uv=False)))
    s = np.linalg.norm(logs - logs.mean(axis=1, keepdims=True), axis=1)
    beta = (r + k * (s - r)) / s
    P = m.condensed_stress(F, state)
    for q in np.flatnonzero(beyond):
        mu_q, lam_q = mu * beta[q], lam + 2.0 * mu * (1.0 - beta[q]) / d
        Fq = F[q : q + 1]
        assert np.allclose(hencky_stress(Fq, mu_q, lam_q), P[q], rtol=1e-10, atol=1e-10 * E)
        Hfd = fd_of(lambda G, a=mu_q, b=lam_q: hencky_stress(G, a, b), Fq, 1e-7)[0]
        assert np.max(np.abs(H[q] - Hfd)) < 1e-6 * np.abs(H[q]).max()
        assert np.abs(H[q] - Hc[q]).max() > 1e-3 * np.abs(Hc[q]).max()
    Hp = m.condensed_hessian(F, state, tangent="secant")
    assert np.linalg.eigvalsh(Hp).min() >= -1e-12 * np.abs(Hp).max()
    with pytest.raises(ValueError, match="tangent"):
        m.condensed_hessian(F, state, tangent="exact")


@pytest.mark.parametrize("d", [2, 3])
def test_elastic_inside_the_yield_surface(d: int) -> None:
    m, hencky = model(d, 0.0), StVKHencky(E, NU, RHO, d)
    F, state = batch(d)
    inside = m.yield_function(F, state) < 0
    assert inside.sum() >= 10
    F = np.ascontiguousarray(F[inside])
    state = state[inside]
    assert np.allclose(m.condensed_energy(F, state), hencky.energy_density(F), rtol=1e-12)
    H, He = m.condensed_hessian(F, state), hencky.energy_hessian(F)
    assert np.allclose(H, He, rtol=1e-12, atol=1e-12 * np.abs(He).max())


@pytest.mark.parametrize("d", [2, 3])
def test_objective_and_isotropic(d: int) -> None:
    m = model(d, 0.1 * E)
    F, state = batch(d)
    rng = np.random.default_rng(3)
    R, Q = rotations(rng, F.shape[0], d), rotations(rng, F.shape[0], d)
    RFQ = np.ascontiguousarray(R @ F @ Q)
    assert np.allclose(m.condensed_energy(RFQ, state), m.condensed_energy(F, state), rtol=1e-10)
    assert np.allclose(
        m.condensed_stress(RFQ, state), R @ m.condensed_stress(F, state) @ Q, atol=1e-9 * E
    )


def test_scene_key_only_for_von_mises(tmp_path) -> None:
    from pnetsim.config import scene_from_dict
    from pnetsim.errors import SceneError

    def scene(material: dict) -> dict:
        return {
            "domain": {"size": [1.0, 1.0], "dx": 0.0625},
            "materials": {"m": {"E": 1e4, "nu": 0.3, "rho": 1.0} | material},
            "bodies": [{"shape": "box", "material": "m", "lower": [0.3, 0.3], "upper": [0.6, 0.6]}],
            "integrator": {"type": "implicit", "dt": 1e-3},
            "time": {"end": 0.01},
        }

    vm = {"elasticity": "stvk_hencky", "plasticity": "von_mises", "yield_stress": 100.0}
    parsed = scene_from_dict(scene(vm | {"energy": "condensed"}))
    assert parsed.energies["m"].condensed
    with pytest.raises(SceneError, match=r"materials\.m\.mu_s"):
        scene_from_dict(scene(vm | {"energy": "condensed", "mu_s": 1.0}))
    dp = {"elasticity": "stvk_hencky", "plasticity": "drucker_prager", "friction_angle": 30.0}
    with pytest.raises(SceneError, match=r"materials\.m\.energy.*von_mises"):
        scene_from_dict(scene(dp | {"energy": "condensed"}))
