#!/usr/bin/env python
"""The F₀ loop accelerated by PETSc's nonlinear solvers instead of pnetsim's Anderson mixing.

    .venv/bin/python bench/fixed_point_accelerators.py [--case snow2d_impact] [--steps N]
        [--accelerator pnetsim|anderson|ngmres|picard] [--unweighted] [PETSc options]

The F₀ loop under the default nesting is the fixed point x = Φ(x), Φ(x) one Newton step on
E(·; F₀ = F(x)) from x (``ImplicitIntegrator._solve``). pnetsim mixes its iterates with its own
mass-weighted Anderson(5) (``integrators.anderson``). Here an outer PETSc SNES with the
options prefix ``fp_`` solves R(y) = y − W Φ(W⁻¹ y) = 0 in the scaled unknowns y = W x, W =
√(nodal mass) per DOF, so that its Euclidean norms are pnetsim's mass-weighted ones
(``--unweighted``: W = 1):

- ``anderson``: SNESANDERSON, with β = 1 a Picard step plus mixing
  (``-fp_snes_anderson_m``, default 5 here as pnetsim's depth; ``-fp_snes_anderson_restart``);
- ``ngmres``: SNESNGMRES (``-fp_snes_ngmres_m``, its line search ``-fp_snes_linesearch_type``);
- ``picard``: plain x ← Φ(x) (SNESNRICHARDSON without a line search), the baseline;
- ``pnetsim``: the integrator as it is, for reference in the same process.

Each outer function evaluation is one F₀ iteration (an expansion point and a Newton step); the
outer solve stops on pnetsim's own criterion (max_i φ_i |Φ(x)_i − x_i| ≤ tolerance · U),
checked in its convergence test, and keeps Φ of the last iterate, as the integrator does. The
script prints the F₀ iterations per step, their largest, and the time per step over the
case's window after one warm-up step (one rank). Separating walls: the active set is updated
after each Newton step, as in the integrator (the outer solver is not told that the map
changed).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def accelerated_solve(integ, outer, weighted: bool):
    """A replacement for ``integ._solve`` that runs the F₀ loop as the outer SNES ``outer``."""
    import numpy as np
    from petsc4py import PETSc

    from pnetsim.integrators.implicit import StepFailure

    def solve(dt, guess):
        v_star = integ._predict(dt, guess)
        pot = integ.potential
        pot.begin(
            integ.particles, integ._material_groups(), dt, v_star, integ._held, integ._v_light
        )
        integ._one_newton = True
        X = integ._X
        w = np.sqrt(integ.system.dof_mass) if weighted else np.ones(X.getLocalSize())
        state = {"count": 0, "change": np.inf, "phi": None}

        def residual(snes, Y, R):
            x = Y.getArray(readonly=True) / w
            X.getArray()[:] = x
            X.getArray()[integ._held] = 0.0
            start = X.getArray(readonly=True).copy()
            pot.expand(pot.deform(X))
            integ._minimize()
            integ._update_active_set()
            phi = X.getArray(readonly=True)
            change = integ._change(phi, start)
            if integ.snes.getIterationNumber() > 0:
                change = max(change, integ._newton_step())
            state.update(count=state["count"] + 1, change=change, phi=phi.copy())
            R.getArray()[:] = Y.getArray(readonly=True) - w * phi

        def converged(snes, its, norms):
            if state["change"] <= integ._vtol:
                return PETSc.SNES.ConvergedReason.CONVERGED_FNORM_ABS
            if its >= integ.settings.max_fixed_point_iterations:
                return PETSc.SNES.ConvergedReason.DIVERGED_MAX_IT
            return PETSc.SNES.ConvergedReason.ITERATING

        outer.reset()  # the active DOFs change from step to step: new work vectors
        Y, R = X.duplicate(), X.duplicate()
        Y.getArray()[:] = w * X.getArray(readonly=True)
        outer.setFunction(residual, R)
        outer.setConvergenceTest(converged)
        outer.solve(None, Y)
        reason = outer.getConvergedReason()
        Y.destroy()
        R.destroy()
        if reason < 0 or state["phi"] is None:
            raise StepFailure(f"outer SNES {reason} after {state['count']} F0 iterations")
        x = X.getArray()
        x[:] = state["phi"]
        integ.stats["fixed_point"] += state["count"]
        integ.fixed_point_counts.append(state["count"])
        if integ.settings.initial_guess == "previous":
            integ._record_acceleration(x, v_star, dt)
        integ.system.to_grid(X, integ._mom, integ._v_light)
        integ.walls.apply(integ.grid.global_view(integ._mom))

    return solve


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="snow2d_impact")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument(
        "--accelerator", choices=["pnetsim", "anderson", "ngmres", "picard"], default="anderson"
    )
    ap.add_argument("--unweighted", action="store_true")
    args, petsc_args = ap.parse_known_args(argv)
    import petsc4py

    petsc4py.init([sys.argv[0], *petsc_args])
    import numpy as np
    from mpi4py import MPI
    from petsc4py import PETSc

    from pnetsim.bench_implicit import elastic_case

    integ, scene, n = elastic_case(args.case, MPI.COMM_SELF)
    outer = None
    if args.accelerator != "pnetsim":
        outer = PETSc.SNES().create(comm=integ.grid.comm)
        outer.setOptionsPrefix("fp_")
        kind = {"anderson": "anderson", "ngmres": "ngmres", "picard": "nrichardson"}
        outer.setType(kind[args.accelerator])
        outer.setTolerances(max_it=integ.settings.max_fixed_point_iterations)
        if args.accelerator == "picard":
            outer.getLineSearch().setType(PETSc.SNESLineSearch.Type.NONE)
        opts = PETSc.Options()
        if args.accelerator == "anderson" and not opts.hasName("fp_snes_anderson_m"):
            opts.setValue("fp_snes_anderson_m", "5")
        outer.setFromOptions()
        integ._solve = accelerated_solve(integ, outer, not args.unweighted)
    dt = scene.integrator.dt
    integ.step(dt)  # compilation, first set-up
    integ.fixed_point_counts.clear()
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        integ.step(dt)
        times.append(time.perf_counter() - t0)
    k = np.array(integ.fixed_point_counts)
    name = args.accelerator + (" (unweighted)" if args.unweighted and outer else "")
    print(
        f"{args.case}: {n} particles, {args.steps} steps after one warm-up, F0 loop by {name}"
        f"{' ' + ' '.join(petsc_args) if petsc_args else ''}: F0 iterations per step "
        f"{k.mean():.2f}, max {k.max()}, steps with >= 6: {int((k >= 6).sum())}, cutbacks "
        f"{integ.stats['cutbacks']}, {1e3 * np.mean(times):.1f} ms per step"
    )
    if outer is not None:
        outer.destroy()
    integ.destroy()
    integ.grid.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
