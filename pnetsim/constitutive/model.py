"""The contract every constitutive model implements.

A model is one material: an elastic energy ψ(F) on the elastic deformation gradient F = F^E,
optionally a plastic return mapping Z with a hardening state. All methods are batched over
particles, float64, dimension ``dim`` in {2, 3}, and never loop over particles in Python.

Per-particle hardening state is a ``(N, len(STATE_FIELDS))`` float64 array shared by every
model; a model reads and writes only the columns it uses and leaves the others unchanged.
"""

from __future__ import annotations

import abc
import math

import numba as nb
import numpy as np

#: Columns of the per-particle state array, in order.
#: ``log_jp``: log of the plastic volume ratio J_p (sand volume correction, Cam-Clay hardening).
#: ``plastic_strain``: accumulated equivalent plastic strain Σ δγ (von Mises and DP hardening).
STATE_FIELDS: tuple[str, ...] = ("log_jp", "plastic_strain")
LOG_JP, PLASTIC_STRAIN = 0, 1


@nb.njit(cache=True, inline="always")
def piola_2d(t00, t01, t10, t11, f00, f01, f10, f11):
    """P = τ F⁻ᵀ = τ cof(F) / det F of one 2×2 τ and F (row-major entries); 0 where det F = 0."""
    det = f00 * f11 - f01 * f10
    inv = 1.0 / det if det != 0.0 else 0.0
    return (
        (t00 * f11 - t01 * f01) * inv,
        (t01 * f00 - t00 * f10) * inv,
        (t10 * f11 - t11 * f01) * inv,
        (t11 * f00 - t10 * f10) * inv,
    )


@nb.njit(cache=True, inline="always")
def piola_row(tau, F, q, out):
    """out[q] = τ_q F_q⁻ᵀ = τ_q cof(F_q) / det F_q (2D, 3D); 0 where det F_q = 0. ``out`` may
    be ``tau`` (each row of τ is read before it is written)."""
    if F.shape[1] == 2:
        out[q, 0, 0], out[q, 0, 1], out[q, 1, 0], out[q, 1, 1] = piola_2d(
            tau[q, 0, 0], tau[q, 0, 1], tau[q, 1, 0], tau[q, 1, 1],
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1],
        )  # fmt: skip
        return
    c00 = F[q, 1, 1] * F[q, 2, 2] - F[q, 1, 2] * F[q, 2, 1]
    c01 = F[q, 1, 2] * F[q, 2, 0] - F[q, 1, 0] * F[q, 2, 2]
    c02 = F[q, 1, 0] * F[q, 2, 1] - F[q, 1, 1] * F[q, 2, 0]
    c10 = F[q, 2, 1] * F[q, 0, 2] - F[q, 2, 2] * F[q, 0, 1]
    c11 = F[q, 2, 2] * F[q, 0, 0] - F[q, 2, 0] * F[q, 0, 2]
    c12 = F[q, 2, 0] * F[q, 0, 1] - F[q, 2, 1] * F[q, 0, 0]
    c20 = F[q, 0, 1] * F[q, 1, 2] - F[q, 0, 2] * F[q, 1, 1]
    c21 = F[q, 0, 2] * F[q, 1, 0] - F[q, 0, 0] * F[q, 1, 2]
    c22 = F[q, 0, 0] * F[q, 1, 1] - F[q, 0, 1] * F[q, 1, 0]
    det = F[q, 0, 0] * c00 + F[q, 0, 1] * c01 + F[q, 0, 2] * c02
    inv = 1.0 / det if det != 0.0 else 0.0
    for i in range(3):
        t0, t1, t2 = tau[q, i, 0], tau[q, i, 1], tau[q, i, 2]
        out[q, i, 0] = (t0 * c00 + t1 * c10 + t2 * c20) * inv
        out[q, i, 1] = (t0 * c01 + t1 * c11 + t2 * c21) * inv
        out[q, i, 2] = (t0 * c02 + t1 * c12 + t2 * c22) * inv


@nb.njit(cache=True)
def _piola_from_kirchhoff(tau, F, out):
    for q in range(F.shape[0]):
        piola_row(tau, F, q, out)


def piola_from_kirchhoff(tau: np.ndarray, F: np.ndarray) -> np.ndarray:
    """P = τ F⁻ᵀ for a batch (compiled; the cofactor matrix of F is F⁻ᵀ det F)."""
    out = np.empty_like(tau)
    _piola_from_kirchhoff(tau, F, out)
    return out


def lame_parameters(E: float, nu: float) -> tuple[float, float]:
    """(μ, λ) from Young's modulus and Poisson's ratio (3D relations, used in 2D too)."""
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


class ConstitutiveModel(abc.ABC):
    """Elasticity plus an optional return mapping, batched over particles.

    Shapes: ``F`` is ``(N, d, d)``, ``state`` is ``(N, len(STATE_FIELDS))``.
    ``kirchhoff`` and ``return_map`` are the explicit step's hot path: compiled, allocation-free
    when ``out`` is given, and safe on ``N == 0``.
    """

    name: str
    dim: int
    E: float
    nu: float
    rho: float

    @property
    def mu(self) -> float:
        return lame_parameters(self.E, self.nu)[0]

    @property
    def lam(self) -> float:
        return lame_parameters(self.E, self.nu)[1]

    def wave_speed(self) -> float:
        """P-wave speed sqrt((λ + 2μ)/ρ), the CFL limit's velocity scale."""
        return math.sqrt((self.lam + 2.0 * self.mu) / self.rho)

    @property
    def is_plastic(self) -> bool:
        return False

    def yield_strain(self) -> float | None:
        """The elastic strain at first yield where a yield stress sets one (von Mises: σ_Y/E),
        else None (elastic materials; sand and snow, whose yield depends on pressure)."""
        return None

    @abc.abstractmethod
    def energy_density(self, F: np.ndarray) -> np.ndarray:
        """Elastic energy density ψ(F) per unit reference volume, shape ``(N,)``."""

    @abc.abstractmethod
    def kirchhoff(self, F: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Kirchhoff stress τ = P Fᵀ = (∂ψ/∂F) Fᵀ, shape ``(N, d, d)``."""

    def first_piola(self, F: np.ndarray) -> np.ndarray:
        """First Piola-Kirchhoff stress P = ∂ψ/∂F = τ F⁻ᵀ."""
        return piola_from_kirchhoff(self.kirchhoff(F), F)

    def energy_and_stress(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ψ(F), P(F)) together (``energy_density``, ``first_piola``); a model whose two
        share their work (an SVD) computes them in one pass."""
        return self.energy_density(F), self.first_piola(F)

    def initial_state(self, n: int) -> np.ndarray:
        """State of ``n`` freshly sampled particles, ``(n, len(STATE_FIELDS))`` (zeros unless the
        model says otherwise, e.g. a pre-consolidated Cam-Clay ``log_jp``)."""
        return np.zeros((n, len(STATE_FIELDS)))

    def yield_function(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """y(F, h): ≤ 0 inside the elastic region. Purely elastic models return −inf."""
        return np.full(F.shape[0], -np.inf)

    def return_map(
        self, F: np.ndarray, state: np.ndarray, tau_out: np.ndarray | None = None
    ) -> None:
        """In place: F ← Z(F) and the hardening update of ``state``. Identity when elastic.

        If ``tau_out`` is given it also receives ``τ(Z(F))``, equal to ``kirchhoff(F)`` after the
        call (to round-off): an explicit step can use it for the next P2G and skip the second SVD.
        """
        if tau_out is not None:
            self.kirchhoff(F, tau_out)

    def target_stress(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """G(F) = τ(Z(F)) F⁻ᵀ (Li et al. 2022), the force PlasticityNet must reproduce.

        Does not modify its arguments.
        """
        Z = F.copy()
        self.return_map(Z, state.copy())
        return self.kirchhoff(Z) @ np.linalg.inv(F).transpose(0, 2, 1)
