"""Trials, not kept: ways to shorten metal2d_stiff's plastic Newton tail, on `pnetsim run`.

After its elastic response the stiff metal's Newton converges linearly (‖∇E‖ × 0.9 per
iteration: the secant tangent is too stiff along the flow direction), 44 iterations in the
impact step. Each trial patches the implicit integrator for this process only:

- ``ew-verified``: Eisenstat-Walker (``-snes_ksp_ew``, pass it) with a step test that does not
  trust a step CG stopped early: where the velocity criterion passes on a step solved looser
  than ``KSP_RTOL``, the next Newton step is solved at ``KSP_RTOL`` and decides. Whether EW's
  speed (3.8× per step, bench/README.md "Looser linear solves") survives a correct stop.
- ``extrapolate``: a line-search pre-check that doubles the Newton step while the energy keeps
  falling (up to 64×), each trial one energy evaluation; the step test measures the undoubled
  step. Whether the secant's short steps are the tail.
- ``contraction``: the step test on the error the last two steps estimate, ρ/(1 − ρ) ‖Y_k‖
  with ρ = ‖Y_k‖ / ‖Y_{k−1}‖ (at most ``RHO_MAX``; ‖Y₁‖ alone at the first step), in place of
  ‖Y_k‖: a linearly converging tail would stop later, a fast one sooner.
  ``contraction-safe``: never sooner than the plain test (the larger of the two).
- ``anderson``: the condensed energy's Newton steps one at a time inside the F₀ loop (its
  expansion is a no-op there), whose Anderson mixing then accelerates the secant tangent's
  linear tail; each Newton step keeps its energy line search, the mixed iterates are not
  checked against the energy. The loop stops on the same velocity test.
- ``none``: the run as it is, for side-by-side timing.

Prints the trial's counters on stderr after `pnetsim run`'s own output. Usage::

    .venv/bin/python bench/newton_tail_trials.py TRIAL run runs/metal2d_stiff.toml \\
        --end-time 0.1 --out DIR [pnetsim run options] [PETSc options]

then ``pnetsim compare out/experiments/metal2d_stiff/explicit_4e-07 DIR`` for its accuracy.
"""

from __future__ import annotations

import sys

import numpy as np

TRIALS = ("ew-verified", "extrapolate", "contraction", "contraction-safe", "anderson", "none")
#: Largest contraction factor the ``contraction`` trial's estimate believes.
RHO_MAX = 0.99


def ew_verified(integrator_cls, counts: dict) -> None:
    from petsc4py import PETSc

    from pnetsim.integrators import implicit

    reason = PETSc.SNES.ConvergedReason
    converged = integrator_cls._converged

    def patched(self, snes, its, norms):
        result = converged(self, snes, its, norms)
        if getattr(self, "_verifying", False) and its > 0:  # the accurate step decides
            self._verifying = False
            snes.setUseEW(True)
            counts["verified"] += result > 0
            return result
        loose = snes.getKSP().getTolerances()[0] > implicit.KSP_RTOL * (1 + 1e-12)
        if result == reason.CONVERGED_SNORM_RELATIVE and snes.getUseEW() and loose:
            self._verifying = True
            counts["checks"] += 1
            snes.setUseEW(False)
            snes.getKSP().setTolerances(rtol=implicit.KSP_RTOL)
            return reason.ITERATING
        return result

    integrator_cls._converged = patched


def extrapolate(integrator_cls, counts: dict) -> None:
    create, newton_step = integrator_cls._create_snes, integrator_cls._newton_step

    def patched_create(self):
        snes = create(self)
        work = {}

        def precheck(X, Y):
            if "v" not in work or work["v"].getSize() != X.getSize():
                work["v"] = X.duplicate()
            trial, lam = work["v"], 1.0
            best = self.potential.objective(snes, X)
            while lam <= 64.0:  # SNES steps to X − λY
                X.copy(trial)
                trial.axpy(-lam, Y)
                energy = self.potential.objective(snes, trial)
                if energy >= best:
                    break
                best, lam = energy, 2.0 * lam
            self._scale = max(lam / 2.0, 1.0)
            counts["steps"] += 1
            counts["doubled"] += self._scale > 1.0
            if self._scale > 1.0:
                Y.scale(self._scale)
                return True
            return False

        snes.setLineSearchPreCheck(precheck)
        return snes

    integrator_cls._create_snes = patched_create
    integrator_cls._newton_step = lambda self: newton_step(self) / getattr(self, "_scale", 1.0)


def contraction(integrator_cls, counts: dict, safe: bool) -> None:
    from petsc4py import PETSc

    reason = PETSc.SNES.ConvergedReason
    converged = integrator_cls._converged

    def patched(self, snes, its, norms):
        if its == 0 or self._one_newton:
            self._last_step = None
            return converged(self, snes, its, norms)
        step, last = self._newton_step(), self._last_step
        self._last_step = step
        if last is None:  # one step: nothing to estimate a rate from
            estimate = step
        else:
            rho = min(step / last, RHO_MAX) if last > 0.0 else 0.0
            estimate = step * rho / (1.0 - rho)
            if safe:  # never stop before the plain step test would
                estimate = max(estimate, step)
        counts["tests"] += 1
        counts["below_step"] += estimate < step
        if estimate <= self._vtol and np.isfinite(norms[2]):
            return reason.CONVERGED_SNORM_RELATIVE
        result = converged(self, snes, its, norms)
        # the plain step test must not decide: only PETSc's own tests and the cap
        return reason.ITERATING if result == reason.CONVERGED_SNORM_RELATIVE else result

    integrator_cls._converged = patched


def anderson(integrator_cls, counts: dict) -> None:
    init = integrator_cls.__init__

    def patched(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.relaxed = True  # the F₀ loop's Newton-step nesting and its Anderson mixing
        self.potential.lag_per_step = False  # a fresh Newton matrix every step, as before
        counts["integrators"] += 1

    integrator_cls.__init__ = patched


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] not in TRIALS:
        sys.exit(f"usage: {sys.argv[0]} {{{'|'.join(TRIALS)}}} run SCENE [options]")
    trial, argv = sys.argv[1], sys.argv[2:]
    from pnetsim import cli

    counts = {
        "ew-verified": {"checks": 0, "verified": 0},
        "extrapolate": {"steps": 0, "doubled": 0},
        "contraction": {"tests": 0, "below_step": 0},
        "contraction-safe": {"tests": 0, "below_step": 0},
        "anderson": {"integrators": 0},
    }.get(trial, {})
    init_petsc = cli._init_petsc

    def init_then_patch(petsc_args: list[str]) -> None:  # PETSc reads its options first
        init_petsc(petsc_args)
        from pnetsim.integrators.implicit import ImplicitIntegrator

        if trial == "ew-verified":
            ew_verified(ImplicitIntegrator, counts)
        elif trial == "extrapolate":
            extrapolate(ImplicitIntegrator, counts)
        elif trial == "anderson":
            anderson(ImplicitIntegrator, counts)
        elif trial.startswith("contraction"):
            contraction(ImplicitIntegrator, counts, safe=trial == "contraction-safe")

    cli._init_petsc = init_then_patch
    rc = cli.main(argv)
    print(f"{trial}: {counts}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
