#!/usr/bin/env python
"""What the parts of one implicit step cost, on one rank, for one bench case (NN = ψ).

    .venv/bin/python bench/step_parts.py [--case sand2d] [--steps 3] [--repeat 20]

After ``--steps`` implicit steps of the case (so that the particles are in motion and every
kernel is compiled), it times each callback and stage an implicit step is made of, at the
last step's state, median of ``--repeat`` calls, in ms: the particles' F(v) gather, an
expansion point (return mapping, ψ and its stress at F₀), the energy evaluation of an iterate,
the Newton matrix's per-particle part (projected ∂²ψ/∂F² + μ_s) and the whole Jacobian
callback, ∇E, the momentum P2G (which also splats the nodal volume and the previous
acceleration's momentum), the predictor with its fill fractions and previous acceleration, and
the active system's renumbering. `pnetsim bench implicit` counts how often a step calls each
(``fp/st``, ``nt/fp``, ``ksp/nt``, ``obj/nt``); `-log_view` shows the stages together.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="sand2d")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args(argv)

    from mpi4py import MPI

    from pnetsim.bench_implicit import elastic_case, median_seconds

    integ, scene, n = elastic_case(args.case, MPI.COMM_SELF)
    dt = scene.integrator.dt
    grid = integ.grid
    for _ in range(args.steps):
        integ.step(dt)
    pot, X, G = integ.potential, integ._X, integ._G
    F = pot.deform(X).copy()
    jac, pmat = integ.snes.getJacobian()[:2]

    def uncached_deform():
        pot._cached = None
        pot.deform(X)

    def hessian_callback():
        pot._assembled_into = None  # as at the first Newton iterate of a step
        pot.hessian(integ.snes, X, jac, pmat)

    shifted = [F, F + 1e-9]  # alternating iterates: nothing is reused between calls

    def alternate():
        shifted.reverse()
        return shifted[0]

    def fresh_evaluation():
        pot._cached = None
        x = X.getArray()
        x += 1e-12 if shifted[0] is F else -1e-12
        alternate()
        pot.evaluate(X)

    parts = {"F(v) gather": uncached_deform}
    for i, sl in pot.groups:
        energy, state = pot.energies[i], integ.particles.state[sl]
        name = scene.material_names[i]
        if energy.relaxed:
            parts[f"{name}: expansion point"] = lambda e=energy, s=sl, h=state: e.expand(F[s], h)
        parts[f"{name}: evaluation"] = lambda e=energy, s=sl: e.evaluate(alternate()[s])
        parts[f"{name}: Newton matrix per particle"] = lambda e=energy, s=sl: e.hessian(F[s])
    parts |= {
        "energy evaluation of an iterate": fresh_evaluation,
        "∇E (evaluation kept)": lambda: pot.gradient(None, X, G),
        "Jacobian callback": hessian_callback,
        "momentum P2G (+ volume, previous accel.)": integ._momentum_p2g,
        "predictor": lambda: integ._predict(dt, "previous"),
        "  fill fractions": integ._fill_fractions,
        "  previous acceleration": integ._previous_acceleration,
        "  active-system renumbering": lambda: integ.system.update(integ._mass),
    }
    op = "matrix-free" if integ.matrix_free else "assembled"
    print(f"{args.case}: {n} particles, {integ.system.n_nodes * grid.dim} DOFs, {op} Newton "
          f"matrix, after {args.steps} steps (1 rank, ms, median of {args.repeat})")  # fmt: skip
    for label, fn in parts.items():
        print(f"  {label:<42} {1e3 * median_seconds(fn, args.repeat):8.3f}")
    integ.destroy()
    grid.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
