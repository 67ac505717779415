"""Where an implicit step's fastest nodes are: per step, the largest solved nodal speed |v_i|
against the step's scale U = max(max_i |v*_i|, |g| Δt), the fill fraction φ_i and mass of
that node, the largest φ-weighted speed max_i φ_i |v_i| (what the convergence test weighs),
and the particles' largest speed after G2P; last, how far the light nodes (below
``--light`` times the heaviest node's mass, default 1e-4) bend their particles' F: the largest
change of F_q(v) when those nodes are held at rest instead.

    .venv/bin/python bench/nodal_speeds.py --scene runs/metal2d_stiff.toml --dt 1e-2 \\
        --steps 4 --energy condensed

One rank; the scene's [integrator] settings (``--set KEY=VALUE`` overrides one, e.g.
``--set initial_guess=previous``). ``--energy condensed`` gives von Mises materials their
condensed energy, ``elastic`` NN = ψ; default: the scene's own energies.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=Path("runs/metal2d_stiff.toml"))
    ap.add_argument("--dt", type=float, help="implicit time step (default: the scene's)")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--energy", choices=("scene", "elastic", "condensed"), default="scene")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--light", type=float, default=1e-4, help="light: m_i below this × max m")
    args = ap.parse_args()

    import tomllib

    import numpy as np
    from mpi4py import MPI

    from pnetsim.bench_implicit import _load, _overrides
    from pnetsim.boundary import Walls
    from pnetsim.config import EnergyConfig
    from pnetsim.constitutive import VonMises
    from pnetsim.integrators import ImplicitIntegrator
    from pnetsim.sampling import sample_particles
    from pnetsim.simulation import grid_for_scene

    dt = args.dt or tomllib.loads(args.scene.read_text())["integrator"]["dt"]
    scene = _load(args.scene.resolve(), dt, 1.0)
    scene = replace(
        scene, integrator=replace(scene.integrator, **_overrides(args.set, scene.integrator))
    )
    if args.energy != "scene":
        energies = {
            name: EnergyConfig(condensed=args.energy == "condensed" and isinstance(m, VonMises))
            for name, m in scene.materials.items()
            if m.is_plastic
        }
        scene = replace(scene, energies=energies)
    grid = grid_for_scene(scene, MPI.COMM_SELF)
    particles, _ = sample_particles(scene, grid)
    imp = ImplicitIntegrator.from_scene(
        scene, grid, particles, Walls(grid, scene.boundary, scene.domain.wall_cells)
    )
    d = grid.dim
    guess = scene.integrator.initial_guess
    print(f"{args.scene}: dt = {dt:g} s, energy {args.energy}, initial_guess {guess}")
    print(
        " step        U   max|v|   /U      phi     m/m_max  max phi|v|   /U  particles max|v|"
        "  light max|dF|"
    )
    solved = {}
    solve = imp._solve

    def watch(step_dt, guess):  # the solved velocities, before G2P moves anything
        solve(step_dt, guess)
        v = imp._X.getArray(readonly=True).copy()
        solved.update(v=v, dF=light_bend(v))

    def light_bend(v):
        """max_q ‖F_q(v) − F_q(v with the light nodes at rest)‖_max."""
        pot = imp.potential
        m = np.repeat(imp.system.node_mass, d)
        F = pot.deform(imp._X).copy()
        X = imp._X.duplicate()
        X.getArray()[:] = np.where(m < args.light * m.max(), 0.0, v)
        pot._cached = None
        bent = np.abs(F - pot.deform(X)).max(initial=0.0)
        pot._cached = None
        X.destroy()
        return bent

    imp._solve = watch
    for k in range(args.steps):
        imp.step(dt)
        v = solved.pop("v")
        U = imp._vtol / scene.integrator.tolerance
        phi = imp._weight if imp._weight is not None else np.ones_like(v)
        m = np.repeat(imp.system.node_mass, d)
        i, j = np.argmax(np.abs(v)), np.argmax(phi * np.abs(v))
        print(
            f"{k + 1:5d} {U:8.3g} {abs(v[i]):8.3g} {abs(v[i]) / U:6.0f} {phi[i]:8.2g} "
            f"{m[i] / m.max():10.2g} {phi[j] * abs(v[j]):10.3g} {phi[j] * abs(v[j]) / U:5.1f} "
            f"{np.abs(imp.particles.v).max():14.3g} {solved.pop('dF'):14.3g}"
        )
    imp.destroy()


if __name__ == "__main__":
    main()
