"""Elastic energies: stress = derivative of ψ, frame indifference, isotropy, rest state."""

from __future__ import annotations

import numpy as np
import pytest
from cm_helpers import deformations, elastic_models, plastic_models, rotations
from hypothesis import given, settings
from hypothesis import strategies as st

NAMES = ["stvk_hencky", "neo_hookean", "neo_hookean_borden"]


def fd_piola(model, F: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of ψ: P_ij ≈ (ψ(F + h e_ij) − ψ(F − h e_ij)) / 2h."""
    d = F.shape[1]
    P = np.empty_like(F)
    for i in range(d):
        for j in range(d):
            Fp, Fm = F.copy(), F.copy()
            Fp[:, i, j] += h
            Fm[:, i, j] -= h
            P[:, i, j] = (model.energy_density(Fp) - model.energy_density(Fm)) / (2 * h)
    return P


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_stress_is_energy_derivative(d: int, name: str) -> None:
    model = elastic_models(d)[name]
    rng = np.random.default_rng(10 + d)
    F = deformations(rng, 40, d, spread=0.4)
    P_fd = fd_piola(model, F)
    scale = model.E
    assert np.allclose(model.first_piola(F), P_fd, rtol=0, atol=1e-6 * scale)
    tau_fd = P_fd @ F.transpose(0, 2, 1)
    assert np.allclose(model.kirchhoff(F), tau_fd, rtol=0, atol=1e-6 * scale)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_objectivity_and_isotropy(d: int, name: str, seed: int) -> None:
    model = elastic_models(d)[name]
    rng = np.random.default_rng(seed)
    n = 16
    F = deformations(rng, n, d, spread=0.5)
    R, Q = rotations(rng, n, d), rotations(rng, n, d)
    psi, tau = model.energy_density(F), model.kirchhoff(F)
    tol = 1e-10 * model.E
    assert np.allclose(model.energy_density(R @ F), psi, rtol=0, atol=tol)
    assert np.allclose(model.energy_density(F @ Q), psi, rtol=0, atol=tol)
    assert np.allclose(model.kirchhoff(R @ F), R @ tau @ R.transpose(0, 2, 1), rtol=0, atol=tol)
    assert np.allclose(model.kirchhoff(F @ Q), tau, rtol=0, atol=tol)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_rest_state_and_out_argument(d: int, name: str) -> None:
    model = elastic_models(d)[name]
    I = np.broadcast_to(np.eye(d), (3, d, d)).copy()
    assert np.allclose(model.kirchhoff(I), 0.0, atol=1e-12)
    assert np.allclose(model.energy_density(I), 0.0, atol=1e-12)
    F = deformations(np.random.default_rng(0), 5, d)
    out = np.full_like(F, np.nan)
    assert model.kirchhoff(F, out) is out
    assert np.array_equal(out, model.kirchhoff(F))
    empty = np.zeros((0, d, d))
    assert model.kirchhoff(empty).shape == (0, d, d)
    assert model.energy_density(empty).shape == (0,)


@pytest.mark.parametrize("d", [2, 3])
def test_hencky_closed_form_and_linearization(d: int) -> None:
    """τ for F = diag(e^ε) is diag(2με + λ tr ε); small strain gives Hooke's law."""
    model = elastic_models(d)["stvk_hencky"]
    eps = np.array([0.1, -0.05, 0.02][:d])
    tau = model.kirchhoff(np.diag(np.exp(eps))[None])
    assert np.allclose(tau[0], np.diag(2 * model.mu * eps + model.lam * eps.sum()), atol=1e-12)
    for name, m in elastic_models(d).items():
        h = 1e-7
        G = np.random.default_rng(3).standard_normal((1, d, d))
        strain = 0.5 * (G + G.transpose(0, 2, 1))[0]
        hooke = 2 * m.mu * strain + m.lam * np.trace(strain) * np.eye(d)
        if name == "neo_hookean_borden":
            hooke = 2 * m.mu * (strain - np.trace(strain) / d * np.eye(d)) + m.kappa * np.trace(
                strain
            ) * np.eye(d)
        tau = m.kirchhoff(np.eye(d)[None] + h * G)[0] / h
        assert np.allclose(tau, hooke, rtol=1e-5, atol=1e-5 * m.E), name


@pytest.mark.parametrize("d", [2, 3])
def test_plastic_models_share_their_elasticity(d: int) -> None:
    F = deformations(np.random.default_rng(4), 10, d)
    ela = elastic_models(d)
    for name, model in plastic_models(d).items():
        ref = ela[model.elasticity]
        assert np.array_equal(model.kirchhoff(F), ref.kirchhoff(F)), name
        assert np.array_equal(model.energy_density(F), ref.energy_density(F)), name


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_energy_and_stress_equal_the_separate_evaluations(d: int, name: str) -> None:
    """One pass gives ``energy_density`` and ``first_piola``, on inverted and collapsed F too."""
    model = elastic_models(d)[name]
    F = deformations(np.random.default_rng(5), 20, d, spread=0.4)
    F[0, 0] *= -1.0  # inverted
    F[1] = np.outer(np.arange(1.0, d + 1), np.ones(d))  # rank one: det F = 0
    psi, P = model.energy_and_stress(F)
    scale = model.E
    np.testing.assert_allclose(psi, model.energy_density(F), rtol=1e-13, atol=1e-13 * scale)
    np.testing.assert_allclose(P, model.first_piola(F), rtol=1e-13, atol=1e-13 * scale)
    empty = np.zeros((0, d, d))
    assert model.energy_and_stress(empty)[1].shape == (0, d, d)
