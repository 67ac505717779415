"""The radial-return energy W_r on StVK-Hencky: the potential of one deviatoric radial return.

With ``l = log max(|σ|, SIGMA_MIN)``, ``e = dev l``, ``s = ‖e‖``, a yield radius ``r`` (log
strain, per particle) and a hardening ratio ``k`` ∈ [0, 1):

    W_r(F) = (μ/d + λ/2)(tr l)² + μ min(s, r)² + 2μ r (s − r)₊ + μ k (s − r)₊²,

so the principal Kirchhoff stress is ``τ = 2μ g(s) e/s + (λ + 2μ/d) tr l``, with
``g = s`` inside the radius and ``r + k (s − r)`` beyond it: the stress of scaling the
deviator back to ``g`` at fixed volume. For von Mises (``r = sqrt(2/3) σ_Y/(2μ)``,
``k = c/(1 + c)``, ``c = sqrt(2/3) ξ/(2μ)``) that scaling *is* the return mapping, a
closest-point projection, so ∂W_r/∂F = G(F) (Ortiz & Stainier 1999; ``VonMises.condensed_*``).
Drucker-Prager's cone radius depends on tr l (non-associative flow): no radius makes W_r
its potential.

Hessian: ``hessian.radial_return_hessian_batch`` (compiled, optionally PSD-projected), the
consistent tangent or the secant one.

Secant tangent. Beyond the radius W_r's consistent tangent has deviatoric curvature 2μk along
e (none for perfect plasticity) and 2μβ across it, β = g(s)/s, while inside it is 2μ. A Newton
step from a plastic particle whose radial curvature is about 0 overshoots, and one that
crosses the surface meets 2μ: at E = 1e10 and Δt = 1e-2 (h = ρΔx²/Δt² = 153 Pa) the line
search cut every step and Newton stalled at every Δt tried (bench/README.md). The secant
tangent puts 2μβ on e too: Hencky's Hessian with (μβ, λ + 2μ(1 − β)/d). As a function of s²
the deviatoric part μ h(s) is concave beyond the radius (dh/d(s²) = β falls with s), so the
quadratic with that curvature at e_k lies above it in e, touching at e_k: the half-quadratic
majorizer of Huber-like penalties (Geman & Reynolds 1992; IRLS), whose minimizing steps do
not overshoot the surface.
"""

from __future__ import annotations

import numpy as np

from pnetsim.constitutive.elasticity import SIGMA_MIN
from pnetsim.constitutive.svd import svd


def radial_energy(F: np.ndarray, radius: np.ndarray, k: float, mu: float, lam: float):
    """W_r(F) per unit reference volume, ``(N,)``. Its gradient is computed by the return
    mapping itself (``VonMises.condensed_stress``)."""
    logs = np.log(np.maximum(np.abs(svd(F)[1]), SIGMA_MIN))
    tr = logs.sum(axis=1)
    s = np.linalg.norm(logs - tr[:, None] / F.shape[1], axis=1)
    over = np.maximum(s - radius, 0.0)
    dev = np.minimum(s, radius) ** 2 + 2.0 * radius * over + k * over**2
    return mu * dev + (mu / F.shape[1] + 0.5 * lam) * tr**2


def radial_hessian(
    F: np.ndarray,
    radius: np.ndarray,
    k: float,
    mu: float,
    lam: float,
    project: bool = True,
    secant: bool = False,
) -> np.ndarray:
    """∂²W_r/∂F², ``(N, d², d²)`` (F row-major), or its secant form (``secant``, the module's
    docstring), each block PSD-projected if ``project``."""
    from pnetsim.constitutive.hessian import radial_return_hessian_batch

    dd = F.shape[1] * F.shape[1]
    out = np.empty((F.shape[0], dd, dd))
    radial_return_hessian_batch(
        np.ascontiguousarray(F, dtype=np.float64),
        np.ascontiguousarray(radius, dtype=np.float64),
        float(k),
        out,
        mu,
        lam,
        SIGMA_MIN,
        bool(project),
        bool(secant),
    )
    return out
