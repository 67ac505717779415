"""Elastoplastic models: return mappings ``Z`` in principal space, with hardening.

Every analytic model works on the rotation-signed SVD ``F = U Σ Vᵀ`` (``pnetsim.constitutive.svd``)
and writes back ``F ← U Σ_new Vᵀ``, so ``Z(RF) = R Z(F)`` and ``Z(FQ) = Z(F) Q`` hold by
construction. ``return_map`` kernels are numba-compiled, serial and allocation-free; the
``yield_function`` methods are numpy (tests, training, implicit solver).

State columns (``pnetsim.constitutive.model.STATE_FIELDS``): ``log_jp`` (Drucker-Prager volume
correction, Cam-Clay hardening) and ``plastic_strain`` = Σ δγ, the accumulated Frobenius norm of
the principal plastic log-strain increments (Drucker-Prager, von Mises).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Literal, get_args

import numpy as np
from numba import njit

from pnetsim.constitutive.elasticity import (
    J_MIN,
    SIGMA_MIN,
    NeoHookean,
    NeoHookeanBorden,
    StVKHencky,
    check_batch,
    check_state,
    det_row,
    neo_hookean_tau_row,
    tau_hencky2,
    tau_hencky3,
)
from pnetsim.constitutive.model import LOG_JP, PLASTIC_STRAIN, STATE_FIELDS, piola_from_kirchhoff
from pnetsim.constitutive.radial import radial_energy, radial_hessian
from pnetsim.constitutive.svd import svd, svd2, svd3_row

SQRT_2_3 = math.sqrt(2.0 / 3.0)
#: The Newton matrix of von Mises's condensed energy: its consistent tangent or the secant one.
CondensedTangent = Literal["consistent", "secant"]
CONDENSED_TANGENTS: tuple[str, ...] = get_args(CondensedTangent)
#: Cam-Clay's floor on the consolidation pressure, p₀ = κ(P0_FLOOR + sinh(ξ max(−log J_p, 0)))
#: (Wolper et al. 2019, eq. 27).
P0_FLOOR = 1e-5


def friction_alpha(friction_angle_deg: float | np.ndarray) -> float | np.ndarray:
    """Drucker-Prager cone slope α = sqrt(2/3)·2 sin φ / (3 − sin φ) (Klar et al. 2016, eq. 26)."""
    s = np.sin(np.deg2rad(friction_angle_deg))
    return SQRT_2_3 * 2.0 * s / (3.0 - s)


def cam_clay_slope(friction_angle_deg: float, dim: int) -> float:
    """Cam-Clay critical-state slope M = α_MC · d / sqrt(2/(6 − d)) (Wolper et al. 2019, §6.1)."""
    return float(friction_alpha(friction_angle_deg)) * dim / math.sqrt(2.0 / (6.0 - dim))


# --------------------------------------------------------------------------- shared kernel bits


@njit(cache=True)
def _write2(F, q, u00, u01, u10, u11, s0, s1, v00, v01, v10, v11):
    """F[q] ← U diag(s0, s1) Vᵀ."""
    F[q, 0, 0] = u00 * s0 * v00 + u01 * s1 * v01
    F[q, 0, 1] = u00 * s0 * v10 + u01 * s1 * v11
    F[q, 1, 0] = u10 * s0 * v00 + u11 * s1 * v01
    F[q, 1, 1] = u10 * s0 * v10 + u11 * s1 * v11


@njit(cache=True)
def _write3(F, q, r, s0, s1, s2):
    """F[q] ← U diag(s0, s1, s2) Vᵀ with U, V from an ``svd3`` result tuple ``r``."""
    for i in range(3):
        a0 = r[3 * i] * s0
        a1 = r[3 * i + 1] * s1
        a2 = r[3 * i + 2] * s2
        for j in range(3):
            F[q, i, j] = a0 * r[12 + 3 * j] + a1 * r[13 + 3 * j] + a2 * r[14 + 3 * j]


# --------------------------------------------------------------------------- Drucker-Prager


@njit(cache=True)
def _dp_principal(s0, s1, s2, d, logjp, qq, mu, lam, coh, vc, alpha, hard, h0, h1, h2, h3):
    """Klar et al. 2016, Alg. 2 in principal space (2D: s2 is ignored).

    Returns (changed, σ_new0..2, log σ_new0..2 (clamped as in ``kirchhoff``), log_jp_new, δq).
    """
    e0 = math.log(max(abs(s0), SIGMA_MIN)) - coh
    e1 = math.log(max(abs(s1), SIGMA_MIN)) - coh
    e2 = math.log(max(abs(s2), SIGMA_MIN)) - coh if d == 3 else 0.0
    tr = e0 + e1 + e2
    t = tr + logjp if vc > 0.0 else tr
    if hard:
        phi = h0 + (h1 * qq - h3) * math.exp(-h2 * qq)
        sp = math.sin(phi * (math.pi / 180.0))
        alpha = SQRT_2_3 * 2.0 * sp / (3.0 - sp)
    if t > 0.0:
        ec = math.exp(coh)
        lj = logjp + vc * tr if vc > 0.0 else logjp
        l2 = coh if d == 3 else 0.0
        dq = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        return True, ec, ec, ec, coh, coh, l2, lj, dq
    lj = 0.0 if vc > 0.0 else logjp
    m = tr / d
    d0 = e0 - m
    d1 = e1 - m
    d2 = e2 - m if d == 3 else 0.0
    nd = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    dg = nd + (d * lam + 2.0 * mu) / (2.0 * mu) * t * alpha
    if dg <= 0.0:
        return False, s0, s1, s2, e0 + coh, e1 + coh, e2 + coh if d == 3 else 0.0, lj, 0.0
    f = dg / nd
    l0 = e0 - f * d0 + coh
    l1 = e1 - f * d1 + coh
    l2 = e2 - f * d2 + coh if d == 3 else 0.0
    return True, math.exp(l0), math.exp(l1), math.exp(l2) if d == 3 else 1.0, l0, l1, l2, lj, dg


@njit(cache=True)
def _dp_2d(F, state, tau, want_tau, mu, lam, coh, vc, alpha, hard, h0, h1, h2, h3):
    for q in range(F.shape[0]):
        u00, u01, u10, u11, s0, s1, v00, v01, v10, v11 = svd2(
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        )
        ch, n0, n1, _, l0, l1, _, lj, dq = _dp_principal(
            s0, s1, 1.0, 2, state[q, 0], state[q, 1], mu, lam, coh, vc, alpha, hard, h0, h1, h2, h3
        )
        state[q, 0] = lj
        state[q, 1] += dq
        if ch:
            _write2(F, q, u00, u01, u10, u11, n0, n1, v00, v01, v10, v11)
        if want_tau:
            tau_hencky2(tau, q, u00, u01, u10, u11, l0, l1, mu, lam)


@njit(cache=True)
def _dp_3d(F, state, tau, want_tau, mu, lam, coh, vc, alpha, hard, h0, h1, h2, h3):
    for q in range(F.shape[0]):
        r = svd3_row(F, q)
        ch, n0, n1, n2, l0, l1, l2, lj, dq = _dp_principal(
            r[9],
            r[10],
            r[11],
            3,
            state[q, 0],
            state[q, 1],
            mu,
            lam,
            coh,
            vc,
            alpha,
            hard,
            h0,
            h1,
            h2,
            h3,
        )
        state[q, 0] = lj
        state[q, 1] += dq
        if ch:
            _write3(F, q, r, n0, n1, n2)
        if want_tau:
            tau_hencky3(tau, q, r, l0, l1, l2, mu, lam)


class DruckerPrager(StVKHencky):
    """Drucker-Prager sand on StVK-Hencky (Klar et al. 2016, §7; volume correction as in
    Tampubolon et al. 2017).

    With ``ε = log max(|Σ|, SIGMA_MIN) − c·1`` (cohesion ``c`` is a log-strain shift),
    ``t = tr ε + log J_p`` (volume correction on) or ``tr ε`` (off) and
    ``α = sqrt(2/3)·2 sin φ/(3 − sin φ)``:

    - ``t > 0`` (tension): ``Σ ← e^c 1``, ``log J_p ← log J_p + v_c tr ε``;
    - else ``log J_p ← 0`` (the stored dilation is used up), ``δγ = ‖ε̂‖ + ((dλ + 2μ)/(2μ)) t α``
      with ``ε̂`` the deviator of ε; elastic if ``δγ ≤ 0``, otherwise
      ``Σ ← exp(ε − δγ ε̂/‖ε̂‖ + c)``.

    ``plastic_strain`` accumulates ``‖ε − ε_new‖`` (δγ on the cone, ‖ε‖ at the tip). With
    ``friction_hardening = (h0, h1, h2, h3)`` the friction angle is Klar's eq. 29,
    ``φ(q) = h0 + (h1 q − h3) e^{−h2 q}`` degrees, ``q = plastic_strain``.
    ``tr ε`` here is the raw one: adding ``log J_p`` to it before the tip update would count the
    stored dilation twice.
    """

    plasticity = "drucker_prager"

    def __init__(
        self,
        E: float,
        nu: float,
        rho: float,
        dim: int,
        friction_angle: float = 30.0,
        cohesion: float = 0.0,
        volume_correction: float = 0.0,
        friction_hardening: tuple[float, float, float, float] | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__(E, nu, rho, dim, name=name if name is not None else self.plasticity)
        if not 0.0 < friction_angle < 90.0:
            raise ValueError(f"friction_angle must be in (0, 90) degrees, got {friction_angle}")
        if not cohesion >= 0.0:
            raise ValueError(f"cohesion must be >= 0, got {cohesion}")
        if not 0.0 <= volume_correction <= 1.0:
            raise ValueError(f"volume_correction must be in [0, 1], got {volume_correction}")
        self.friction_angle = float(friction_angle)
        self.cohesion = float(cohesion)
        self.volume_correction = float(volume_correction)
        self.friction_hardening = (
            None if friction_hardening is None else tuple(float(h) for h in friction_hardening)
        )
        self.alpha = float(friction_alpha(self.friction_angle))

    @property
    def is_plastic(self) -> bool:
        return True

    def _params(self) -> dict[str, object]:
        return super()._params() | {
            "friction_angle": self.friction_angle,
            "cohesion": self.cohesion,
            "volume_correction": self.volume_correction,
            "friction_hardening": self.friction_hardening,
        }

    def _kernel_args(self) -> tuple:
        hard = self.friction_hardening is not None
        h = self.friction_hardening if hard else (0.0, 0.0, 0.0, 0.0)
        return (self._mu, self._lam, self.cohesion, self.volume_correction, self.alpha, hard, *h)

    def return_map(
        self, F: np.ndarray, state: np.ndarray, tau_out: np.ndarray | None = None
    ) -> None:
        tau, want = self._tau_target(F, state, tau_out)
        (_dp_2d if self.dim == 2 else _dp_3d)(F, state, tau, want, *self._kernel_args())

    def alpha_of(self, state: np.ndarray) -> np.ndarray:
        """Cone slope α per particle (depends on ``plastic_strain`` under friction hardening)."""
        if self.friction_hardening is None:
            return np.full(state.shape[0], self.alpha)
        h0, h1, h2, h3 = self.friction_hardening
        q = state[:, PLASTIC_STRAIN]
        return friction_alpha(h0 + (h1 * q - h3) * np.exp(-h2 * q))

    def yield_function(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """``y = min(‖dev τ̃‖ + α tr τ̃, 2μ‖ε‖)`` (stress units), ``τ̃ = 2μ ε̂ + (dλ + 2μ)(t/d) 1``.

        The first term is Klar's cone on the cohesion-shifted, volume-corrected strain; the
        second admits the tip itself, where a particle with stored dilation log J_p > 0 sits.
        """
        check_batch(F, self.dim)
        d = self.dim
        eps = np.log(np.maximum(np.abs(svd(F)[1]), SIGMA_MIN)) - self.cohesion
        tr = eps.sum(axis=1)
        t = tr + state[:, LOG_JP] if self.volume_correction > 0.0 else tr
        dev = np.linalg.norm(eps - tr[:, None] / d, axis=1)
        cone = 2.0 * self._mu * dev + self.alpha_of(state) * (d * self._lam + 2.0 * self._mu) * t
        return np.minimum(cone, 2.0 * self._mu * np.linalg.norm(eps, axis=1))


# --------------------------------------------------------------------------- von Mises


@njit(cache=True)
def _vm_principal(s0, s1, s2, d, qq, mu, sy0, xi):
    """Radial return in Hencky strain with linear isotropic hardening (2D: s2 is ignored).

    Returns (changed, σ_new0..2, log σ_new0..2 (clamped as in ``kirchhoff``), δγ).
    """
    e0 = math.log(max(abs(s0), SIGMA_MIN))
    e1 = math.log(max(abs(s1), SIGMA_MIN))
    e2 = math.log(max(abs(s2), SIGMA_MIN)) if d == 3 else 0.0
    m = (e0 + e1 + e2) / d
    d0 = e0 - m
    d1 = e1 - m
    d2 = e2 - m if d == 3 else 0.0
    nd = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    dg = (nd - SQRT_2_3 * (sy0 + xi * qq) / (2.0 * mu)) / (1.0 + SQRT_2_3 * xi / (2.0 * mu))
    if dg <= 0.0:
        return False, s0, s1, s2, e0, e1, e2, 0.0
    f = dg / nd
    l0 = e0 - f * d0
    l1 = e1 - f * d1
    l2 = e2 - f * d2 if d == 3 else 0.0
    return True, math.exp(l0), math.exp(l1), math.exp(l2) if d == 3 else 1.0, l0, l1, l2, dg


@njit(cache=True)
def _vm_2d(F, state, tau, want_tau, mu, lam, sy0, xi):
    for q in range(F.shape[0]):
        u00, u01, u10, u11, s0, s1, v00, v01, v10, v11 = svd2(
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        )
        ch, n0, n1, _, l0, l1, _, dg = _vm_principal(s0, s1, 1.0, 2, state[q, 1], mu, sy0, xi)
        if ch:
            state[q, 1] += dg
            _write2(F, q, u00, u01, u10, u11, n0, n1, v00, v01, v10, v11)
        if want_tau:
            tau_hencky2(tau, q, u00, u01, u10, u11, l0, l1, mu, lam)


@njit(cache=True)
def _vm_3d(F, state, tau, want_tau, mu, lam, sy0, xi):
    for q in range(F.shape[0]):
        r = svd3_row(F, q)
        ch, n0, n1, n2, l0, l1, l2, dg = _vm_principal(
            r[9], r[10], r[11], 3, state[q, 1], mu, sy0, xi
        )
        if ch:
            state[q, 1] += dg
            _write3(F, q, r, n0, n1, n2)
        if want_tau:
            tau_hencky3(tau, q, r, l0, l1, l2, mu, lam)


class VonMises(StVKHencky):
    """von Mises metal on StVK-Hencky, radial return in log strain (Simo & Hughes 1998, §8;
    MPM course notes; docs/method.md §6).

    Yield convention ``y = ‖dev τ‖ − sqrt(2/3) σ_Y ≤ 0`` (so in 3D uniaxial stress yields at
    τ₁₁ = σ_Y), ``σ_Y = σ_Y0 + ξ q`` with ``q = plastic_strain``. The return is the consistent
    one for linear hardening: ``δγ = (‖ε̂‖ − sqrt(2/3) σ_Y/(2μ)) / (1 + sqrt(2/3) ξ/(2μ))``,
    ``Σ ← exp(ε − δγ ε̂/‖ε̂‖)``, ``q ← q + δγ``, so the result lies on the *hardened* surface
    (ξ = 0 is docs/method.md §6's formula exactly). ``det Z(F) = det F`` whenever all
    σᵢ > SIGMA_MIN.
    """

    plasticity = "von_mises"

    def __init__(
        self,
        E: float,
        nu: float,
        rho: float,
        dim: int,
        yield_stress: float,
        hardening_modulus: float = 0.0,
        name: str | None = None,
    ) -> None:
        super().__init__(E, nu, rho, dim, name=name if name is not None else self.plasticity)
        if not yield_stress >= 0.0:
            raise ValueError(f"yield_stress must be >= 0, got {yield_stress}")
        if not hardening_modulus >= 0.0:
            raise ValueError(f"hardening_modulus must be >= 0, got {hardening_modulus}")
        self.yield_stress = float(yield_stress)
        self.hardening_modulus = float(hardening_modulus)

    @property
    def is_plastic(self) -> bool:
        return True

    def yield_strain(self) -> float:
        return self.yield_stress / self.E

    def _params(self) -> dict[str, object]:
        return super()._params() | {
            "yield_stress": self.yield_stress,
            "hardening_modulus": self.hardening_modulus,
        }

    def return_map(
        self, F: np.ndarray, state: np.ndarray, tau_out: np.ndarray | None = None
    ) -> None:
        tau, want = self._tau_target(F, state, tau_out)
        kernel = _vm_2d if self.dim == 2 else _vm_3d
        kernel(F, state, tau, want, self._mu, self._lam, self.yield_stress, self.hardening_modulus)

    def current_yield_stress(self, state: np.ndarray) -> np.ndarray:
        return self.yield_stress + self.hardening_modulus * state[:, PLASTIC_STRAIN]

    # ---------------------------------------------------------------- condensed energy
    # The radial return is a closest-point projection in Hencky's energy norm, so one step of
    # it has a potential (Ortiz & Stainier 1999): W_r of ``pnetsim.constitutive.radial`` with
    # r = sqrt(2/3) σ_Y(q)/(2μ) and k = c/(1 + c), c = sqrt(2/3) ξ/(2μ), and ∂W/∂F = G(F)
    # exactly. It is what a perfect PlasticityNet would learn (docs/method.md §4): NN = W makes
    # the correction term vanish, so the implicit step needs neither μ_s nor an F₀ loop.

    def _radial_constants(self, state: np.ndarray) -> tuple[np.ndarray, float]:
        """(yield radius r per particle in log strain, hardening ratio k)."""
        c = SQRT_2_3 * self.hardening_modulus / (2.0 * self._mu)
        return SQRT_2_3 * self.current_yield_stress(state) / (2.0 * self._mu), c / (1.0 + c)

    def condensed_energy(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """W(F; q) per unit reference volume, ``(N,)``: the potential of one radial return."""
        check_batch(F, self.dim)
        return radial_energy(F, *self._radial_constants(state), self._mu, self._lam)

    def condensed_stress(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """∂W/∂F = G(F) = τ(Z(F)) F⁻ᵀ, the return-mapped stress (F and state untouched)."""
        Z, tau = F.copy(), np.empty_like(F)
        self.return_map(Z, state.copy(), tau_out=tau)
        return piola_from_kirchhoff(tau, F)

    def condensed_hessian(
        self,
        F: np.ndarray,
        state: np.ndarray,
        project: bool = True,
        tangent: CondensedTangent = "consistent",
    ) -> np.ndarray:
        """∂²W/∂F², ``(N, d², d²)`` (F row-major), each block PSD-projected if ``project``:
        the consistent tangent of the radial return, or (``tangent = "secant"``) the secant
        one, whose deviatoric curvature beyond the yield radius is 2μβ along the flow
        direction too (``pnetsim.constitutive.radial``, "Secant tangent")."""
        check_batch(F, self.dim)
        if tangent not in CONDENSED_TANGENTS:
            raise ValueError(f"tangent must be one of {CONDENSED_TANGENTS}, got {tangent!r}")
        r, k = self._radial_constants(state)
        return radial_hessian(F, r, k, self._mu, self._lam, project, tangent == "secant")

    def yield_function(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """``y = ‖dev τ‖ − sqrt(2/3) σ_Y(q)`` (Pa)."""
        check_batch(F, self.dim)
        tau = self.principal_kirchhoff(svd(F)[1])
        dev = np.linalg.norm(tau - tau.mean(axis=1, keepdims=True), axis=1)
        return dev - SQRT_2_3 * self.current_yield_stress(state)


# --------------------------------------------------------------------------- Cam-Clay


@njit(cache=True)
def _cc_p0(logjp, kappa, xi):
    """Consolidation pressure p₀ = κ(P0_FLOOR + sinh(ξ max(−log J_p, 0)))."""
    return kappa * (P0_FLOOR + math.sinh(xi * max(-logjp, 0.0)))


@njit(cache=True)
def _cc_principal(s0, s1, s2, d, logjp, p0, mu, kappa, M, beta, hard):
    """Non-associative Cam-Clay return (Wolper et al. 2019, §5; 2D: s2 is ignored), p₀ =
    ``_cc_p0(logjp)``.

    Returns (changed, σ_new0, σ_new1, σ_new2, log_jp_new).
    """
    J = s0 * s1 * s2 if d == 3 else s0 * s1
    jc = max(J, J_MIN)
    p = -0.5 * kappa * (jc * jc - 1.0)
    if p > p0 or p < -beta * p0:
        if p > p0:
            jn = math.sqrt(1.0 - 2.0 * p0 / kappa)
        else:
            jn = math.sqrt(1.0 + 2.0 * beta * p0 / kappa)
        r = jn ** (1.0 / d)
        lj = logjp + math.log(jc / jn) if hard else logjp
        return True, r, r, r, lj
    jm = jc ** (-2.0 / d)
    b0 = jm * s0 * s0
    b1 = jm * s1 * s1
    b2 = jm * s2 * s2 if d == 3 else 0.0
    mean = (b0 + b1 + b2) / d
    d0 = b0 - mean
    d1 = b1 - mean
    d2 = b2 - mean if d == 3 else 0.0
    ss = mu * mu * (d0 * d0 + d1 * d1 + d2 * d2)
    coef = 0.5 * (6.0 - d) * (1.0 + 2.0 * beta)
    yp = M * M * (p + beta * p0) * (p - p0)
    ys = coef * ss
    if ys + yp <= 0.0:
        return False, s0, s1, s2, logjp
    # Scale ŝ by tt at fixed J (so p is unchanged and y = 0 exactly): b̄_new = m 1 + tt dev b̄,
    # with m fixed by det b̄_new = 1.
    tt = math.sqrt(-yp / ys)
    if d == 2:
        m = math.sqrt(1.0 + tt * tt * d0 * d0)
    else:
        e2 = d0 * d1 + d0 * d2 + d1 * d2
        e3 = d0 * d1 * d2
        m = mean
        if m * m * m + tt * tt * e2 * m + tt * tt * tt * e3 < 1.0:
            m = 1.0 + tt * max(abs(d0), abs(d1), abs(d2))
        for _ in range(60):
            f = m * m * m + tt * tt * e2 * m + tt * tt * tt * e3 - 1.0
            step = f / (3.0 * m * m + tt * tt * e2)
            m -= step
            if abs(step) <= 1e-15 * m:
                break
    r = jc ** (1.0 / d)
    n0 = r * math.sqrt(max(m + tt * d0, 0.0))
    n1 = r * math.sqrt(max(m + tt * d1, 0.0))
    n2 = r * math.sqrt(max(m + tt * d2, 0.0)) if d == 3 else 1.0
    lj = logjp
    if hard and p0 > 0.0:
        # Wolper et al. 2019, §5.3: log J_p follows the point p_x where the segment from the
        # ellipse centre (p_c, 0) to the trial state (p, q) meets the yield surface.
        pc = 0.5 * (1.0 - beta) * p0
        a = 0.5 * (1.0 + beta) * p0
        dp = p - pc
        q2 = 0.5 * (6.0 - d) * ss
        px = pc + M * a / math.sqrt((1.0 + 2.0 * beta) * q2 + M * M * dp * dp) * dp
        arg = 1.0 - 2.0 * px / kappa
        if arg > J_MIN * J_MIN:
            lj = logjp + math.log(jc / math.sqrt(arg))
    return True, n0, n1, n2, lj


@njit(cache=True)
def _cc_inside(F, q, d, p0, mu, kappa, M, beta):
    """Whether ``_cc_principal`` would leave F[q] unchanged, from the invariants of F Fᵀ (no
    SVD): J = det F, ‖dev b̄‖² = ‖b̄‖² − (tr b̄)²/d with b̄ = J^{−2/d} F Fᵀ. False also where
    det F ≤ J_MIN, which the SVD path handles."""
    J = det_row(F, q, d)
    if not J > J_MIN:
        return False
    p = -0.5 * kappa * (J * J - 1.0)
    if p > p0 or p < -beta * p0:
        return False
    jm = J ** (-2.0 / d)
    tr = 0.0
    sq = 0.0
    for i in range(d):
        for j in range(i, d):
            b = 0.0
            for k in range(d):
                b += F[q, i, k] * F[q, j, k]
            b *= jm
            if i == j:
                tr += b
                sq += b * b
            else:
                sq += 2.0 * b * b
    coef = 0.5 * (6.0 - d) * (1.0 + 2.0 * beta)
    ys = coef * mu * mu * (sq - tr * tr / d)
    yp = M * M * (p + beta * p0) * (p - p0)
    return ys + yp <= 0.0


@njit(cache=True)
def _cc_2d(F, state, tau, want_tau, mu, lam, kappa, M, beta, xi, hard):
    for q in range(F.shape[0]):
        p0 = _cc_p0(state[q, 0], kappa, xi)
        if _cc_inside(F, q, 2, p0, mu, kappa, M, beta):
            if want_tau:
                neo_hookean_tau_row(F, q, tau, mu, lam, True)
            continue
        u00, u01, u10, u11, s0, s1, v00, v01, v10, v11 = svd2(
            F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1]
        )
        ch, n0, n1, _, lj = _cc_principal(s0, s1, 1.0, 2, state[q, 0], p0, mu, kappa, M, beta, hard)
        if ch:
            state[q, 0] = lj
            _write2(F, q, u00, u01, u10, u11, n0, n1, v00, v01, v10, v11)
        if want_tau:
            neo_hookean_tau_row(F, q, tau, mu, lam, True)


@njit(cache=True)
def _cc_3d(F, state, tau, want_tau, mu, lam, kappa, M, beta, xi, hard):
    for q in range(F.shape[0]):
        p0 = _cc_p0(state[q, 0], kappa, xi)
        if _cc_inside(F, q, 3, p0, mu, kappa, M, beta):
            if want_tau:
                neo_hookean_tau_row(F, q, tau, mu, lam, True)
            continue
        r = svd3_row(F, q)
        ch, n0, n1, n2, lj = _cc_principal(
            r[9], r[10], r[11], 3, state[q, 0], p0, mu, kappa, M, beta, hard
        )
        if ch:
            state[q, 0] = lj
            _write3(F, q, r, n0, n1, n2)
        if want_tau:
            neo_hookean_tau_row(F, q, tau, mu, lam, True)


class CamClay(NeoHookeanBorden):
    """Non-associative Cam-Clay snow on Neo-Hookean-Borden (CD-MPM, Wolper et al. 2019).

    ``p₀ = κ(1e-5 + sinh(ξ max(−log J_p, 0)))``, ``p = −(κ/2)(J² − 1)``,
    ``ŝ = μ J^{−2/d} dev(Σ²)``, ``y = ((6 − d)/2)(1 + 2β)‖ŝ‖² + M²(p + βp₀)(p − p₀)``.

    - ``p > p₀`` / ``p < −βp₀``: project to the compressive / tensile tip,
      ``J_new = sqrt(1 − 2p₀/κ)`` / ``sqrt(1 + 2βp₀/κ)``, ``Σ ← J_new^{1/d} 1``,
      ``log J_p ← log J_p + log(J / J_new)``.
    - else, if ``y > 0``: scale ŝ onto the surface at fixed J (the isochoric ``J^{−2/d} Σ²`` is
      rebuilt with unit determinant, so ``y(Z(F)) = 0`` to round-off) and harden through the
      point where the segment from the ellipse centre to the trial state meets the surface.

    ``hardening = False`` freezes ``log_jp``; ``initial_log_jp < 0`` pre-consolidates the
    material (``initial_state``).
    """

    plasticity = "cam_clay"

    def __init__(
        self,
        E: float,
        nu: float,
        rho: float,
        dim: int,
        friction_angle: float,
        beta: float,
        xi: float,
        hardening: bool = True,
        initial_log_jp: float = 0.0,
        name: str | None = None,
    ) -> None:
        super().__init__(E, nu, rho, dim, name=name if name is not None else self.plasticity)
        if not 0.0 < friction_angle < 90.0:
            raise ValueError(f"friction_angle must be in (0, 90) degrees, got {friction_angle}")
        if not beta >= 0.0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        if not xi >= 0.0:
            raise ValueError(f"xi must be >= 0, got {xi}")
        if not initial_log_jp <= 0.0:
            raise ValueError(f"initial_log_jp must be <= 0, got {initial_log_jp}")
        self.friction_angle = float(friction_angle)
        self.beta = float(beta)
        self.xi = float(xi)
        self.hardening = bool(hardening)
        self.initial_log_jp = float(initial_log_jp)
        self.M = cam_clay_slope(self.friction_angle, self.dim)

    @property
    def is_plastic(self) -> bool:
        return True

    def _params(self) -> dict[str, object]:
        return super()._params() | {
            "friction_angle": self.friction_angle,
            "beta": self.beta,
            "xi": self.xi,
            "hardening": self.hardening,
            "initial_log_jp": self.initial_log_jp,
        }

    def initial_state(self, n: int) -> np.ndarray:
        state = np.zeros((n, len(STATE_FIELDS)))
        state[:, LOG_JP] = self.initial_log_jp
        return state

    def consolidation_pressure(self, log_jp: np.ndarray) -> np.ndarray:
        """p₀(log J_p) = κ(1e-5 + sinh(ξ max(−log J_p, 0)))."""
        return self.kappa * (P0_FLOOR + np.sinh(self.xi * np.maximum(-log_jp, 0.0)))

    def return_map(
        self, F: np.ndarray, state: np.ndarray, tau_out: np.ndarray | None = None
    ) -> None:
        tau, want = self._tau_target(F, state, tau_out)
        (_cc_2d if self.dim == 2 else _cc_3d)(
            F,
            state,
            tau,
            want,
            self._mu,
            self._lam,
            self.kappa,
            self.M,
            self.beta,
            self.xi,
            self.hardening,
        )

    def pressure(self, F: np.ndarray) -> np.ndarray:
        """Kirchhoff pressure p = −(κ/2)(J² − 1), J = max(det F, J_MIN)."""
        J = np.maximum(np.linalg.det(F), J_MIN)
        return -0.5 * self.kappa * (J**2 - 1.0)

    def yield_function(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        """``y = ((6 − d)/2)(1 + 2β)‖ŝ‖² + M²(p + βp₀)(p − p₀)`` (Pa²)."""
        check_batch(F, self.dim)
        d = self.dim
        sigma = svd(F)[1]
        J = np.maximum(np.prod(sigma, axis=1), J_MIN)
        b = J[:, None] ** (-2.0 / d) * sigma**2
        s2 = self._mu**2 * ((b - b.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
        p = -0.5 * self.kappa * (J**2 - 1.0)
        p0 = self.consolidation_pressure(state[:, LOG_JP])
        return 0.5 * (6.0 - d) * (1.0 + 2.0 * self.beta) * s2 + self.M**2 * (p + self.beta * p0) * (
            p - p0
        )


# --------------------------------------------------------------------------- learned von Mises


class LearnedVonMises(NeoHookean):
    """Neo-Hookean + von Mises with a learned return mapping (Li et al. 2022; docs/method.md §5).

    ``y(Σ) = ‖dev τ̂(Σ)‖ − sqrt(2/3) σ_Y`` with the Neo-Hookean principal stress
    ``τ̂ = μ(Σ² − 1) + λ log J``. If ``y > 0``: ``δγ = clip(δγ_θ(Σ), 0, ‖ε̂‖)``,
    ``Σ ← exp(ε − δγ ε̂/‖ε̂‖)`` (``det`` preserved by construction), ``plastic_strain += δγ``.

    ``delta_gamma`` maps principal stretches ``(N, d)`` float64 ndarray → ``(N,)`` array-like
    (a torch model wrapped to accept/return numpy is fine), or is the path of a return-mapping
    model file written by ``train/return_mapping.py`` (``models/metal2d_nh_return.pt``; loaded by
    ``pnetsim.nn.return_mapping.load_return_mapping``, which checks dim, ν and σ_Y/E against
    this material). When omitted, the exact δγ found by bisection (``exact_delta_gamma``) is
    used: the reference the network is trained towards. Runs in numpy; perfect plasticity only.
    """

    plasticity = "von_mises"

    def __init__(
        self,
        E: float,
        nu: float,
        rho: float,
        dim: int,
        yield_stress: float,
        delta_gamma: Callable[[np.ndarray], np.ndarray] | str | os.PathLike | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__(E, nu, rho, dim, name=name if name is not None else "learned_von_mises")
        if not yield_stress >= 0.0:
            raise ValueError(f"yield_stress must be >= 0, got {yield_stress}")
        self.yield_stress = float(yield_stress)
        if isinstance(delta_gamma, str | os.PathLike):
            from pnetsim.nn.return_mapping import load_return_mapping  # torch only when asked

            delta_gamma = load_return_mapping(delta_gamma, self)
        self.delta_gamma = delta_gamma if delta_gamma is not None else self.exact_delta_gamma

    @property
    def is_plastic(self) -> bool:
        return True

    def yield_strain(self) -> float:
        return self.yield_stress / self.E

    def _params(self) -> dict[str, object]:
        return super()._params() | {"yield_stress": self.yield_stress}

    def yield_principal(self, sigma: np.ndarray) -> np.ndarray:
        """y(Σ) for principal stretches ``(N, d)`` (Pa)."""
        b = sigma**2
        dev = self._mu * np.linalg.norm(b - b.mean(axis=1, keepdims=True), axis=1)
        return dev - SQRT_2_3 * self.yield_stress

    def yield_function(self, F: np.ndarray, state: np.ndarray) -> np.ndarray:
        check_batch(F, self.dim)
        return self.yield_principal(svd(F)[1])

    @staticmethod
    def log_strain_split(sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ε, ε̂/‖ε̂‖, ‖ε̂‖) with ε = log max(|Σ|, SIGMA_MIN); the direction is 0 where ‖ε̂‖ = 0."""
        eps = np.log(np.maximum(np.abs(sigma), SIGMA_MIN))
        dev = eps - eps.mean(axis=1, keepdims=True)
        norm = np.linalg.norm(dev, axis=1)
        n = np.divide(dev, norm[:, None], out=np.zeros_like(dev), where=norm[:, None] > 0.0)
        return eps, n, norm

    def project_principal(self, sigma: np.ndarray, delta_gamma: np.ndarray) -> np.ndarray:
        """Z_θ(Σ) = exp(ε − δγ ε̂/‖ε̂‖), δγ clipped to [0, ‖ε̂‖], on every row (no yield test)."""
        eps, n, norm = self.log_strain_split(sigma)
        dg = np.clip(np.asarray(delta_gamma, dtype=np.float64).reshape(-1), 0.0, norm)
        return np.exp(eps - dg[:, None] * n)

    def exact_delta_gamma(self, sigma: np.ndarray, iterations: int = 100) -> np.ndarray:
        """δγ with y(Z(Σ)) = 0, by bisection on [0, ‖ε̂‖] (0 where y(Σ) ≤ 0)."""
        eps, n, norm = self.log_strain_split(sigma)
        lo = np.zeros_like(norm)
        hi = norm.copy()
        active = self.yield_principal(sigma) > 0.0
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            outside = self.yield_principal(np.exp(eps - mid[:, None] * n)) > 0.0
            lo = np.where(outside, mid, lo)
            hi = np.where(outside, hi, mid)
        return np.where(active, 0.5 * (lo + hi), 0.0)

    def return_map(
        self, F: np.ndarray, state: np.ndarray, tau_out: np.ndarray | None = None
    ) -> None:
        check_batch(F, self.dim)
        check_state(state, F.shape[0])
        self._learned_return_map(F, state)
        if tau_out is not None:
            self.kirchhoff(F, tau_out)

    def _learned_return_map(self, F: np.ndarray, state: np.ndarray) -> None:
        if F.shape[0] == 0:
            return
        U, sigma, V = svd(F)
        plastic = np.flatnonzero(self.yield_principal(sigma) > 0.0)
        if plastic.size == 0:
            return
        s = sigma[plastic]
        dg = np.asarray(self.delta_gamma(s), dtype=np.float64).reshape(-1)
        if dg.shape[0] != plastic.size:
            raise ValueError(f"delta_gamma returned {dg.shape[0]} values for {plastic.size} rows")
        norm = self.log_strain_split(s)[2]
        dg = np.clip(dg, 0.0, norm)
        s_new = self.project_principal(s, dg)
        F[plastic] = (U[plastic] * s_new[:, None, :]) @ V[plastic].transpose(0, 2, 1)
        state[plastic, PLASTIC_STRAIN] += dg
