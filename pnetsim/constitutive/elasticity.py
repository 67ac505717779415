"""Isotropic hyperelastic models: StVK-Hencky, Neo-Hookean, Neo-Hookean-Borden.

All energies are per unit reference volume; ``τ = (∂ψ/∂F) Fᵀ`` is the Kirchhoff stress.

Degenerate inputs (documented clamps, tested in ``tests/constitutive/test_degenerate_inputs.py``):

- Hencky log strains use ``log max(|σᵢ|, SIGMA_MIN)`` (as Ziran's StVK-Hencky and
  Drucker-Prager do, with their own floors): an inverted particle (a negative σ of the
  rotation-signed SVD) is treated as its mirror image, ``|σ|``, not as a crushed one, and only
  a collapsed direction (``|σ| ≤ SIGMA_MIN``) gets the floor, a large but finite compressive
  stress instead of NaN.
- Neo-Hookean models use ``J_c = max(det F, J_MIN)`` in ``log J`` and ``J^{-2/d}``.

Inside the clamps the stress is exactly ∂ψ/∂F of the clamped energy.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pnetsim.constitutive.model import ConstitutiveModel, lame_parameters, piola_2d, piola_row
from pnetsim.constitutive.svd import svd, svd2, svd3_row

#: Floor on principal stretches inside log strains (Hencky models and their plasticity).
SIGMA_MIN = 1e-6
#: Floor on J = det F inside log J and J^{-2/d} (Neo-Hookean models).
J_MIN = 1e-6


def check_batch(F: np.ndarray, dim: int) -> np.ndarray:
    """Validate a batch of deformation gradients: float64, shape ``(N, dim, dim)``."""
    if not isinstance(F, np.ndarray) or F.dtype != np.float64:
        raise TypeError("F must be a float64 numpy array")
    if F.ndim != 3 or F.shape[1] != dim or F.shape[2] != dim:
        raise ValueError(f"F must have shape (N, {dim}, {dim}), got {F.shape}")
    return F


def check_state(state: np.ndarray, n: int) -> np.ndarray:
    if not isinstance(state, np.ndarray) or state.dtype != np.float64:
        raise TypeError("state must be a float64 numpy array")
    if state.ndim != 2 or state.shape[0] != n or state.shape[1] < 2:
        raise ValueError(f"state must have shape ({n}, 2), got {state.shape}")
    return state


# --------------------------------------------------------------------------- StVK-Hencky kernels


@njit(cache=True, inline="always")
def hencky_tau_2d(u00, u01, u10, u11, l0, l1, mu, lam):
    """(τ₀₀, τ₀₁, τ₁₁) of τ = U diag(2μl + λ tr l) Uᵀ (StVK-Hencky from log-stretches l)."""
    ltr = lam * (l0 + l1)
    t0 = 2.0 * mu * l0 + ltr
    t1 = 2.0 * mu * l1 + ltr
    return (
        u00 * u00 * t0 + u01 * u01 * t1,
        u00 * u10 * t0 + u01 * u11 * t1,
        u10 * u10 * t0 + u11 * u11 * t1,
    )


@njit(cache=True)
def tau_hencky2(tau, q, u00, u01, u10, u11, l0, l1, mu, lam):
    """tau[q] ← U diag(2μl + λ tr l) Uᵀ (``hencky_tau_2d``)."""
    a, b, c = hencky_tau_2d(u00, u01, u10, u11, l0, l1, mu, lam)
    tau[q, 0, 0], tau[q, 0, 1], tau[q, 1, 0], tau[q, 1, 1] = a, b, b, c


@njit(cache=True)
def tau_hencky3(tau, q, r, l0, l1, l2, mu, lam):
    """tau[q] ← U diag(2μl + λ tr l) Uᵀ with U from an ``svd3`` result tuple ``r``."""
    ltr = lam * (l0 + l1 + l2)
    t0 = 2.0 * mu * l0 + ltr
    t1 = 2.0 * mu * l1 + ltr
    t2 = 2.0 * mu * l2 + ltr
    for i in range(3):
        for j in range(i, 3):
            v = r[3 * i] * r[3 * j] * t0 + r[3 * i + 1] * r[3 * j + 1] * t1
            v += r[3 * i + 2] * r[3 * j + 2] * t2
            tau[q, i, j] = v
            tau[q, j, i] = v


@njit(cache=True)
def _hencky_tau_2d(F, out, mu, lam):
    for q in range(F.shape[0]):
        u00, u01, u10, u11, s0, s1, _, _, _, _ = svd2(
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        )
        l0, l1 = math.log(max(abs(s0), SIGMA_MIN)), math.log(max(abs(s1), SIGMA_MIN))
        tau_hencky2(out, q, u00, u01, u10, u11, l0, l1, mu, lam)


@njit(cache=True)
def _hencky_tau_3d(F, out, mu, lam):
    for q in range(F.shape[0]):
        r = svd3_row(F, q)
        l0 = math.log(max(abs(r[9]), SIGMA_MIN))
        l1 = math.log(max(abs(r[10]), SIGMA_MIN))
        l2 = math.log(max(abs(r[11]), SIGMA_MIN))
        tau_hencky3(out, q, r, l0, l1, l2, mu, lam)


@njit(cache=True)
def _hencky_energy_piola_2d(F, psi, P, mu, lam):
    """psi[q] ← μ‖l‖² + ½λ(tr l)², P[q] ← τ F⁻ᵀ: one SVD for both (``energy_and_stress``)."""
    for q in range(F.shape[0]):
        u00, u01, u10, u11, s0, s1, _, _, _, _ = svd2(
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        )
        l0, l1 = math.log(max(abs(s0), SIGMA_MIN)), math.log(max(abs(s1), SIGMA_MIN))
        tr = l0 + l1
        psi[q] = mu * (l0 * l0 + l1 * l1) + 0.5 * lam * tr * tr
        a, b, c = hencky_tau_2d(u00, u01, u10, u11, l0, l1, mu, lam)
        P[q, 0, 0], P[q, 0, 1], P[q, 1, 0], P[q, 1, 1] = piola_2d(
            a, b, b, c, F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        )


@njit(cache=True)
def _hencky_energy_piola_3d(F, psi, P, mu, lam):
    for q in range(F.shape[0]):
        r = svd3_row(F, q)
        l0 = math.log(max(abs(r[9]), SIGMA_MIN))
        l1 = math.log(max(abs(r[10]), SIGMA_MIN))
        l2 = math.log(max(abs(r[11]), SIGMA_MIN))
        tr = l0 + l1 + l2
        psi[q] = mu * (l0 * l0 + l1 * l1 + l2 * l2) + 0.5 * lam * tr * tr
        tau_hencky3(P, q, r, l0, l1, l2, mu, lam)
        piola_row(P, F, q, P)


@njit(cache=True)
def det_row(F, q, d):
    """det F[q] (``d`` = 2 or 3), by cofactors along the first row."""
    if d == 2:
        return F[q, 0, 0] * F[q, 1, 1] - F[q, 0, 1] * F[q, 1, 0]
    return (
        F[q, 0, 0] * (F[q, 1, 1] * F[q, 2, 2] - F[q, 1, 2] * F[q, 2, 1])
        - F[q, 0, 1] * (F[q, 1, 0] * F[q, 2, 2] - F[q, 1, 2] * F[q, 2, 0])
        + F[q, 0, 2] * (F[q, 1, 0] * F[q, 2, 1] - F[q, 1, 1] * F[q, 2, 0])
    )


@njit(cache=True)
def _neo_hookean_tau(F, out, mu, lam, borden):
    for q in range(F.shape[0]):
        neo_hookean_tau_row(F, q, out, mu, lam, borden)


@njit(cache=True, inline="always")
def neo_hookean_tau_2d(f00, f01, f10, f11, mu, lam, borden):
    """(τ₀₀, τ₀₁, τ₁₁) of ``neo_hookean_tau_row`` for one 2D F, J_c = max(det F, J_MIN):
    μ(b − I) + λ log J_c I, or (Borden) μ J_c⁻¹ dev b + (κ/2)(J_c² − 1) I, b = FFᵀ."""
    jc = max(f00 * f11 - f01 * f10, J_MIN)
    b00 = f00 * f00 + f01 * f01
    b01 = f00 * f10 + f01 * f11
    b11 = f10 * f10 + f11 * f11
    if borden:
        scale = mu / jc
        diag = -0.5 * scale * (b00 + b11) + 0.5 * (2.0 / 3.0 * mu + lam) * (jc * jc - 1.0)
    else:
        scale = mu
        diag = -mu + lam * math.log(jc)
    return scale * b00 + diag, scale * b01, scale * b11 + diag


@njit(cache=True)
def neo_hookean_tau_row(F, q, out, mu, lam, borden):
    """out[q] ← μ(b − I) + λ log J_c I, or (Borden) μ J_c^{-2/d} dev b + (κ/2)(J_c² − 1) I."""
    d = F.shape[1]
    if d == 2:
        a, b, c = neo_hookean_tau_2d(
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1], mu, lam, borden
        )
        out[q, 0, 0], out[q, 0, 1], out[q, 1, 0], out[q, 1, 1] = a, b, b, c
        return
    kappa = 2.0 / 3.0 * mu + lam
    jc = max(det_row(F, q, d), J_MIN)
    trb = 0.0
    for i in range(d):
        for j in range(i, d):
            s = 0.0
            for k in range(d):
                s += F[q, i, k] * F[q, j, k]
            out[q, i, j] = s
        trb += out[q, i, i]
    if borden:
        scale = mu * jc ** (-2.0 / d)
        diag = -scale * trb / d + 0.5 * kappa * (jc * jc - 1.0)
    else:
        scale = mu
        diag = -mu + lam * math.log(jc)
    for i in range(d):
        for j in range(i, d):
            v = scale * out[q, i, j]
            if i == j:
                v += diag
            out[q, i, j] = v
            out[q, j, i] = v


@njit(cache=True)
def _neo_hookean_energy_piola_2d(F, psi, P, mu, lam, borden):
    """``_neo_hookean_energy_piola_3d`` in 2D, through τ (a generic-d loop ran 2D 3–5× slower:
    bench/hessian_bench.py)."""
    kappa = 2.0 / 3.0 * mu + lam
    for q in range(F.shape[0]):
        f00, f01, f10, f11 = F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        jc = max(f00 * f11 - f01 * f10, J_MIN)
        trc = f00 * f00 + f01 * f01 + f10 * f10 + f11 * f11
        logj = math.log(jc)
        if borden:
            psi[q] = 0.5 * mu * (trc / jc - 2.0) + 0.5 * kappa * (0.5 * (jc * jc - 1.0) - logj)
        else:
            psi[q] = 0.5 * mu * (trc - 2.0) - mu * logj + 0.5 * lam * logj * logj
        a, b, c = neo_hookean_tau_2d(f00, f01, f10, f11, mu, lam, borden)
        P[q, 0, 0], P[q, 0, 1], P[q, 1, 0], P[q, 1, 1] = piola_2d(a, b, b, c, f00, f01, f10, f11)


@njit(cache=True)
def _neo_hookean_energy_piola_3d(F, psi, P, mu, lam, borden):
    """psi[q] ← ψ(F[q]), P[q] ← τ F⁻ᵀ of ``NeoHookean`` (``NeoHookeanBorden`` if ``borden``) in
    3D, as P = s F + t F⁻ᵀ (b F⁻ᵀ = F): s = μ, t = λ log J_c − μ, or (Borden) s = μ J_c^{-2/3},
    t = (κ/2)(J_c² − 1) − s tr b / 3; F⁻ᵀ = cof F / det F, and P = 0 where det F = 0, as
    ``piola_row``. Written out: τ and its product with cof F took twice the time
    (bench/hessian_bench.py)."""
    kappa = 2.0 / 3.0 * mu + lam
    for q in range(F.shape[0]):
        f00, f01, f02 = F[q, 0, 0], F[q, 0, 1], F[q, 0, 2]
        f10, f11, f12 = F[q, 1, 0], F[q, 1, 1], F[q, 1, 2]
        f20, f21, f22 = F[q, 2, 0], F[q, 2, 1], F[q, 2, 2]
        c00, c01, c02 = f11 * f22 - f12 * f21, f12 * f20 - f10 * f22, f10 * f21 - f11 * f20
        c10, c11, c12 = f21 * f02 - f22 * f01, f22 * f00 - f20 * f02, f20 * f01 - f21 * f00
        c20, c21, c22 = f01 * f12 - f02 * f11, f02 * f10 - f00 * f12, f00 * f11 - f01 * f10
        det = f00 * c00 + f01 * c01 + f02 * c02
        jc = max(det, J_MIN)
        logj = math.log(jc)
        trc = (
            f00 * f00 + f01 * f01 + f02 * f02 + f10 * f10 + f11 * f11 + f12 * f12
            + f20 * f20 + f21 * f21 + f22 * f22
        )  # fmt: skip
        if borden:
            j23 = math.exp(-2.0 / 3.0 * logj)
            psi[q] = 0.5 * mu * (j23 * trc - 3.0) + 0.5 * kappa * (0.5 * (jc * jc - 1.0) - logj)
            s = mu * j23
            t = 0.5 * kappa * (jc * jc - 1.0) - s * trc / 3.0
        else:
            psi[q] = 0.5 * mu * (trc - 3.0) - mu * logj + 0.5 * lam * logj * logj
            s = mu
            t = lam * logj - mu
        if det == 0.0:
            s = t = 0.0
        else:
            t /= det
        P[q, 0, 0], P[q, 0, 1], P[q, 0, 2] = s * f00 + t * c00, s * f01 + t * c01, s * f02 + t * c02
        P[q, 1, 0], P[q, 1, 1], P[q, 1, 2] = s * f10 + t * c10, s * f11 + t * c11, s * f12 + t * c12
        P[q, 2, 0], P[q, 2, 1], P[q, 2, 2] = s * f20 + t * c20, s * f21 + t * c21, s * f22 + t * c22


#: The (2D, 3D) kernels ``kernel(F, psi, P, μ, λ, ...)`` of each model's ``energy_and_stress``.
_HENCKY_ENERGY_PIOLA = (_hencky_energy_piola_2d, _hencky_energy_piola_3d)
_NEO_HOOKEAN_ENERGY_PIOLA = (_neo_hookean_energy_piola_2d, _neo_hookean_energy_piola_3d)


# --------------------------------------------------------------------------- models


class ElasticModel(ConstitutiveModel):
    """Shared constructor and plumbing of the isotropic elastic models."""

    elasticity: str = ""

    def __init__(self, E: float, nu: float, rho: float, dim: int, name: str | None = None) -> None:
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        if not E > 0.0:
            raise ValueError(f"E must be > 0, got {E}")
        if not -1.0 < nu < 0.5:
            raise ValueError(f"nu must be in (-1, 0.5), got {nu}")
        if not rho > 0.0:
            raise ValueError(f"rho must be > 0, got {rho}")
        self.E, self.nu, self.rho, self.dim = float(E), float(nu), float(rho), int(dim)
        self.name = name if name is not None else self.elasticity
        self._mu, self._lam = lame_parameters(self.E, self.nu)

    @property
    def mu(self) -> float:
        return self._mu

    @property
    def lam(self) -> float:
        return self._lam

    def _compiled_energy_and_stress(self, F: np.ndarray, kernels: tuple, *args) -> tuple:
        """``energy_and_stress`` by the model's (2D, 3D) compiled pair of kernels."""
        check_batch(F, self.dim)
        psi, P = np.empty(F.shape[0]), np.empty_like(F)
        kernels[self.dim - 2](F, psi, P, self._mu, self._lam, *args)
        return psi, P

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self._params().items())
        return f"{type(self).__name__}({params})"

    def _params(self) -> dict[str, object]:
        return {"name": self.name, "dim": self.dim, "E": self.E, "nu": self.nu, "rho": self.rho}

    def kirchhoff(self, F: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        check_batch(F, self.dim)
        if out is None:
            out = np.empty_like(F)
        self._tau(F, out)
        return out

    def _tau_target(
        self, F: np.ndarray, state: np.ndarray, tau_out: np.ndarray | None
    ) -> tuple[np.ndarray, bool]:
        """Validate return-map arguments; the array a kernel writes τ(Z(F)) to, and whether."""
        check_batch(F, self.dim)
        check_state(state, F.shape[0])
        if tau_out is None:
            if getattr(self, "_no_tau", None) is None:
                self._no_tau = np.empty((0, self.dim, self.dim))
            return self._no_tau, False
        if tau_out.shape != F.shape or tau_out.dtype != np.float64:
            raise ValueError(f"tau_out must be float64 of shape {F.shape}, got {tau_out.shape}")
        return tau_out, True

    def _tau(self, F: np.ndarray, out: np.ndarray) -> None:
        raise NotImplementedError

    def principal_kirchhoff(self, sigma: np.ndarray) -> np.ndarray:
        """Principal Kirchhoff stresses τ̂(σ) ``(N, d)`` for (signed) singular values σ."""
        raise NotImplementedError

    def energy_hessian(
        self, F: np.ndarray, project: bool = True, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Hessian ∂²ψ/∂F² of ``energy_density``, ``(N, d², d²)``, F flattened row-major.

        Symmetric; with ``project`` each block is the nearest PSD matrix (eigenvalues clamped
        at 0, exact in the principal basis). In the clamp regions it is the Hessian of the
        clamped energy (see ``pnetsim.constitutive.hessian``). Compiled, serial,
        allocation-free when ``out`` is given, safe on ``N == 0``.
        """
        from pnetsim.constitutive.hessian import MODEL_CODES, energy_hessian_batch

        check_batch(F, self.dim)
        dd = self.dim * self.dim
        shape = (F.shape[0], dd, dd)
        if out is None:
            out = np.empty(shape)
        elif out.shape != shape or out.dtype != np.float64:
            raise ValueError(f"out must be float64 of shape {shape}, got {out.shape}")
        code = MODEL_CODES[self.elasticity]
        energy_hessian_batch(F, out, code, self._mu, self._lam, SIGMA_MIN, J_MIN, bool(project))
        return out


class StVKHencky(ElasticModel):
    """St. Venant-Kirchhoff in Hencky strain (Klar et al. 2016, eq. 7).

    ``ψ = μ‖ε‖² + ½λ(tr ε)²``, ``ε = log max(|Σ|, SIGMA_MIN)``, ``τ = U diag(2με + λ tr ε 1) Uᵀ``.
    """

    elasticity = "stvk_hencky"

    def _tau(self, F: np.ndarray, out: np.ndarray) -> None:
        (_hencky_tau_2d if self.dim == 2 else _hencky_tau_3d)(F, out, self._mu, self._lam)

    def energy_density(self, F: np.ndarray) -> np.ndarray:
        check_batch(F, self.dim)
        eps = np.log(np.maximum(np.abs(svd(F)[1]), SIGMA_MIN))
        return self._mu * (eps**2).sum(axis=1) + 0.5 * self._lam * eps.sum(axis=1) ** 2

    def energy_and_stress(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._compiled_energy_and_stress(F, _HENCKY_ENERGY_PIOLA)

    def principal_kirchhoff(self, sigma: np.ndarray) -> np.ndarray:
        eps = np.log(np.maximum(np.abs(sigma), SIGMA_MIN))
        return 2.0 * self._mu * eps + self._lam * eps.sum(axis=1, keepdims=True)


def _jc(F: np.ndarray) -> np.ndarray:
    return np.maximum(np.linalg.det(F), J_MIN)


class NeoHookean(ElasticModel):
    """Compressible Neo-Hookean (Bonet & Wood; MPM course notes, Jiang et al. 2016, eq. 6.5).

    ``ψ = ½μ(tr FᵀF − d) − μ log J + ½λ(log J)²``, ``τ = μ(FFᵀ − I) + λ log J I``,
    with ``J = max(det F, J_MIN)``.
    """

    elasticity = "neo_hookean"

    def _tau(self, F: np.ndarray, out: np.ndarray) -> None:
        _neo_hookean_tau(F, out, self._mu, self._lam, False)

    def energy_density(self, F: np.ndarray) -> np.ndarray:
        check_batch(F, self.dim)
        logj = np.log(_jc(F))
        trc = np.einsum("nij,nij->n", F, F)
        return 0.5 * self._mu * (trc - self.dim) - self._mu * logj + 0.5 * self._lam * logj**2

    def energy_and_stress(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._compiled_energy_and_stress(F, _NEO_HOOKEAN_ENERGY_PIOLA, False)

    def principal_kirchhoff(self, sigma: np.ndarray) -> np.ndarray:
        logj = np.log(np.maximum(np.prod(sigma, axis=1, keepdims=True), J_MIN))
        return self._mu * (sigma**2 - 1.0) + self._lam * logj


class NeoHookeanBorden(ElasticModel):
    """Neo-Hookean with Borden's volumetric term, as used with Cam-Clay (Wolper et al. 2019, §4).

    ``ψ = ½μ(J^{-2/d} tr b − d) + ½κ(½(J² − 1) − log J)``, ``κ = (2/3)μ + λ``,
    ``τ = μ J^{-2/d} dev b + (κ/2)(J² − 1) I`` with ``b = FFᵀ``, ``J = max(det F, J_MIN)``.
    """

    elasticity = "neo_hookean_borden"

    @property
    def kappa(self) -> float:
        """Bulk modulus κ = (2/3)μ + λ."""
        return 2.0 / 3.0 * self._mu + self._lam

    def _tau(self, F: np.ndarray, out: np.ndarray) -> None:
        _neo_hookean_tau(F, out, self._mu, self._lam, True)

    def energy_density(self, F: np.ndarray) -> np.ndarray:
        check_batch(F, self.dim)
        J = _jc(F)
        trb = np.einsum("nij,nij->n", F, F)
        dev = 0.5 * self._mu * (J ** (-2.0 / self.dim) * trb - self.dim)
        return dev + 0.5 * self.kappa * (0.5 * (J**2 - 1.0) - np.log(J))

    def energy_and_stress(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._compiled_energy_and_stress(F, _NEO_HOOKEAN_ENERGY_PIOLA, True)

    def principal_kirchhoff(self, sigma: np.ndarray) -> np.ndarray:
        d = self.dim
        J = np.maximum(np.prod(sigma, axis=1, keepdims=True), J_MIN)
        b = sigma**2
        dev = b - b.mean(axis=1, keepdims=True)
        return self._mu * J ** (-2.0 / d) * dev + 0.5 * self.kappa * (J**2 - 1.0)
