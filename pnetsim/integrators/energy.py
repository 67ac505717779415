"""Per-particle energies Ψ(F) the implicit solver minimizes (docs/method.md §3–4).

- Elastic materials: Ψ = ψ(F), the material's own hyperelastic energy (exact Newton).
- von Mises with ``energy = "condensed"``: Ψ = W(F; qⁿ), the exact potential of one radial
  return (``CondensedEnergy``): Newton on the plastic step itself, no F₀ loop.
- Plastic materials: the relaxed energy, locally exact at the expansion point F₀
  (Li et al. 2022, "PlasticityNet"):

      Ψ(F; F₀, h) = NN(F, F₀; h) − (∂NN/∂F(F₀, F₀; h) − G(F₀)) : F + ½ μ_s ‖F − F₀‖²,

  with G(F) = τ(Z(F)) F⁻ᵀ the return-mapped stress and h the hardening state of Z(F₀).
  ``NN`` is a TorchScript PlasticityNet or, for ``energy = "elastic"``, NN(F, F₀; h) = ψ(F).
  At F = F₀ the stress is G(F₀) whatever NN is, so the fixed point F₀ = F(v) is exact.

The network runs only on the particles whose F₀ the return mapping moves (Z(F₀) ≠ F₀). On the
others G(F₀) = ∂ψ/∂F(F₀), so NN = ψ makes Ψ = ψ there: the exact energy of a particle that stays
elastic, where a network would only approximate it, at a fraction of the cost. Which particles
use which NN is fixed with F₀, so Ψ stays smooth during each minimization (bench/README.md:
the network's cost scales with the yielding share, `yld`: 8–63 % of the particles on the 2D decks).
Nor does it run where F₀ or h lies outside its training ranges (``EnergyModel.outside``): there
it extrapolates, and an MLP's extrapolation is unbounded below. A lone snow clump compacted
against a separating wall drove the incremental potential with snow2d.pt from 10.7 to −1.5e10
in one Newton step and the clump to 7e4 m/s; with NN = ψ on those particles the step converges
(bench/README.md, "A lone clump against a separating ceiling"). Ψ stays exact at F₀ either way.

μ_s acts where it is needed (``regularize = "plastic"``, the default): on particles whose
F₀ the return mapping moves (Z(F₀) ≠ F₀). Elsewhere NN = ψ is the exact energy and μ_s would
only slow the F₀ loop down (it contracts by about μ_s/(μ_s + k + h) per iteration even in
elastic regions); ``"all"`` regularizes every particle, as the paper does.

The Newton matrix uses each particle's ∂²Ψ/∂F² projected to SPD: for ``"elastic"`` that is
the analytic projected ∂²ψ/∂F² + μ_s I; for a network, ``hessian = "network"`` takes the
network's exact Hessian (eigen-projected) where it runs, ``"elastic"`` the material's analytic
one + μ_s I (cheaper; the exact gradient and the energy line search keep Newton a descent
method).
"""

from __future__ import annotations

from typing import Literal, get_args

import numba as nb
import numpy as np

from pnetsim.constitutive.model import ConstitutiveModel, piola_from_kirchhoff
from pnetsim.constitutive.plasticity import CondensedTangent

HessianKind = Literal["elastic", "network"]
HESSIAN_KINDS: tuple[str, ...] = get_args(HessianKind)
#: Arrays (Ψ, ∂Ψ/∂F) an energy evaluation writes into, or None for new ones.
Outputs = tuple[np.ndarray, np.ndarray] | None
Regularize = Literal["plastic", "all"]


@nb.njit(cache=True)
def _relax(F, F0, L, mu, nn, dnn, psi, P):
    """psi[q] = nn[q] + μ_q ½‖F − F₀‖² − L : F and P[q] = dnn[q] + μ_q (F − F₀) − L."""
    d = F.shape[1]
    for q in range(F.shape[0]):
        acc = 0.0
        for i in range(d):
            for j in range(d):
                dF = F[q, i, j] - F0[q, i, j]
                acc += 0.5 * mu[q] * dF * dF - L[q, i, j] * F[q, i, j]
                P[q, i, j] = dnn[q, i, j] + (mu[q] * dF - L[q, i, j])
        psi[q] = nn[q] + acc


@nb.njit(cache=True)
def _yielded(Z, F0, moved):
    """moved[q] ← ‖Z_q − F₀_q‖ > 1e-12 ‖F₀_q‖ (Frobenius): the return mapping moved F₀.
    Returns how many it moved."""
    count = 0
    for q in range(F0.shape[0]):
        dz = f = 0.0
        for i in range(F0.shape[1]):
            for j in range(F0.shape[2]):
                e = Z[q, i, j] - F0[q, i, j]
                dz += e * e
                f += F0[q, i, j] * F0[q, i, j]
        moved[q] = dz > 1e-24 * f
        count += moved[q]
    return count


@nb.njit(cache=True)
def _add_diagonal(H, mu):
    """H[q] += μ_q I (compiled: numpy's strided or fancy-indexed diagonal took 0.26 and 2.4 ms
    on sand2d's 20.9 k 4×4 blocks)."""
    for q in range(H.shape[0]):
        for r in range(H.shape[1]):
            H[q, r, r] += mu[q]


def _into(values: tuple[np.ndarray, np.ndarray], out: Outputs) -> tuple[np.ndarray, np.ndarray]:
    if out is None:
        return values
    out[0][:], out[1][:] = values
    return out


def project_spd(H: np.ndarray) -> np.ndarray:
    """Symmetric eigen-projection of a batch of symmetric matrices: negative eigenvalues → 0."""
    w, Q = np.linalg.eigh(0.5 * (H + H.transpose(0, 2, 1)))
    return (Q * np.maximum(w, 0.0)[:, None, :]) @ Q.transpose(0, 2, 1)


class ElasticEnergy:
    """Ψ(F) = ψ(F): hyperelasticity, no expansion point."""

    relaxed = False

    def __init__(self, model: ConstitutiveModel) -> None:
        self.model = model

    def begin(self, state: np.ndarray) -> None:
        """No-op: ψ has no state."""

    def expand(self, F0: np.ndarray, state: np.ndarray) -> None:
        """No-op: elasticity has no expansion point."""

    def evaluate(self, F: np.ndarray, out: Outputs = None) -> tuple[np.ndarray, np.ndarray]:
        """(Ψ(F), ∂Ψ/∂F) per particle (into ``out`` if given)."""
        return _into(self.model.energy_and_stress(F), out)

    def hessian(self, F: np.ndarray) -> np.ndarray:
        return self.model.energy_hessian(F, project=True)


class CondensedEnergy:
    """Ψ(F) = W(F; qⁿ), the condensed energy of one radial return (``energy = "condensed"``,
    von Mises only: ``VonMises.condensed_energy``). ∂W/∂F = G(F) exactly, so the minimizer is
    the plastic step itself: no expansion point, no μ_s, no F₀ loop. The Newton matrix is the
    secant tangent (``tangent = "secant"``, ``DEFAULT_TANGENT``) or the consistent one,
    PSD-projected (``pnetsim.constitutive.radial``, "Secant tangent")."""

    relaxed = False
    #: The consistent tangent stalls Newton on the stiff metal at every Δt (bench/README.md).
    DEFAULT_TANGENT: CondensedTangent = "secant"

    def __init__(self, model, tangent: CondensedTangent = DEFAULT_TANGENT) -> None:
        self.model, self.tangent = model, tangent
        self.state: np.ndarray | None = None

    def begin(self, state: np.ndarray) -> None:
        """Freeze the step's hardening state qⁿ (the yield radius of W)."""
        self.state = state

    def expand(self, F0: np.ndarray, state: np.ndarray) -> None:
        """No-op: W has no expansion point."""

    def evaluate(self, F: np.ndarray, out: Outputs = None) -> tuple[np.ndarray, np.ndarray]:
        """(W(F; qⁿ), G(F)) per particle (into ``out`` if given)."""
        values = (
            self.model.condensed_energy(F, self.state),
            self.model.condensed_stress(F, self.state),
        )
        return _into(values, out)

    def hessian(self, F: np.ndarray) -> np.ndarray:
        return self.model.condensed_hessian(F, self.state, project=True, tangent=self.tangent)


class RelaxedEnergy:
    """Ψ(F; F₀, h) of a plastic material, with NN = ψ (``network=None``) or a PlasticityNet.

    ``network`` follows ``pnetsim.nn.EnergyModel``: ``gradient(F, F0, h) -> (NN, ∂NN/∂F)`` and
    ``hessian(F, F0, h) -> ∂²NN/∂F²``.
    """

    relaxed = True

    def __init__(
        self,
        model: ConstitutiveModel,
        mu_s: float,
        network=None,
        hessian: HessianKind = "elastic",
        regularize: Regularize = "plastic",
    ) -> None:
        self.model, self.mu_s, self.network, self.hessian_kind = model, mu_s, network, hessian
        self.regularize = regularize
        self.F0 = self.h = self.L = self.mu = None
        self.yielding = 0
        #: Yielding particles at the current expansion point whose F₀ or h lies outside the
        #: network's training ranges (they use NN = ψ).
        self.outside = 0
        self._plastic: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (q, F₀, h)
        self._elastic_rows: np.ndarray | None = None  # the other particles (NN = ψ)
        self._evaluated: tuple | None = None  # (F, NN, ∂NN/∂F) of the last evaluation

    def begin(self, state: np.ndarray) -> None:
        """No-op: h comes with each expansion point."""

    def expand(self, F0: np.ndarray, state: np.ndarray) -> None:
        """Set the expansion point: h ← state of Z(F₀), the particles the network runs on (Z(F₀)
        ≠ F₀, F₀ and h within its training ranges), L ← ∂NN/∂F(F₀, F₀; h) − G(F₀), and the
        per-particle μ_s (``regularize = "plastic"``: only where Z(F₀) ≠ F₀)."""
        self.F0 = F0.copy()
        Z, h = F0.copy(), state.copy()
        tau = np.empty_like(F0)
        self.model.return_map(Z, h, tau_out=tau)
        G = piola_from_kirchhoff(tau, F0)
        self.h = h
        moved = np.empty(F0.shape[0], np.bool_)
        self.yielding = _yielded(Z, F0, moved)
        if self.network is not None:  # its values belong to the old expansion point
            self._evaluated = None
            q = np.flatnonzero(moved)
            outside = self.network.outside(self.F0[q], h[q])
            self.outside = int(np.count_nonzero(outside))
            q = q[~outside]
            self._plastic = (q, self.F0[q], h[q])
            keep = np.ones(F0.shape[0], np.bool_)
            keep[q] = False
            self._elastic_rows = np.flatnonzero(keep)
        self.L = np.subtract(self._nn(F0)[1], G, out=G)
        self.mu = np.full(F0.shape[0], self.mu_s) if self.regularize == "all" else moved * self.mu_s

    def _nn(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(NN, ∂NN/∂F) at ``F``: ψ and its stress in one compiled pass, one network pass on
        the yielding particles. Where those are most particles, ψ runs on the others only
        (else it runs on all: copying most rows out and back costs more than the compiled pass
        on the few). The last is kept while ``F`` stays (and, for a network, the expansion
        point): ``expand`` evaluates at F₀, where the next iterate sits, and SNES asks for E
        and ∇E there."""
        last = self._evaluated
        if last is None or not np.array_equal(last[0], F):
            q = self._plastic[0] if self.network is not None else ()
            rest = self._elastic_rows
            if len(q) and rest.size < len(q):
                nn, dnn = np.empty(F.shape[0]), np.empty_like(F)
                if rest.size:
                    nn[rest], dnn[rest] = self.model.energy_and_stress(F[rest])
            else:
                nn, dnn = self.model.energy_and_stress(F)
            if len(q):
                _, F0, h = self._plastic
                nn[q], dnn[q] = self.network.gradient(F[q], F0, h)
            last = self._evaluated = (F.copy(), nn, dnn)
        return last[1], last[2]

    def evaluate(self, F: np.ndarray, out: Outputs = None) -> tuple[np.ndarray, np.ndarray]:
        """(Ψ(F; F₀, h), ∂Ψ/∂F) per particle (into ``out`` if given)."""
        nn, dnn = self._nn(F)
        psi, P = out if out is not None else (np.empty_like(nn), np.empty_like(dnn))
        _relax(F, self.F0, self.L, self.mu, nn, dnn, psi, P)
        return psi, P

    def hessian(self, F: np.ndarray) -> np.ndarray:
        H = np.ascontiguousarray(self.model.energy_hessian(F, project=True))
        if self.network is not None and self.hessian_kind == "network" and self._plastic[0].size:
            q, F0, h = self._plastic
            H[q] = project_spd(self.network.hessian(F[q], F0, h))
        _add_diagonal(H, self.mu)
        return H
