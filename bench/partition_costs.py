"""A grid node's share of a step against a particle's: the weight of nodes in the cuts of
``pnetsim.partition`` (``NODE_COST``).

Times steps of a scene as written and of the same scene with its bodies shrunk to one small
cube (a few hundred particles on the same grid), for the explicit and the implicit
integrator (NN = ψ). The small run's step is charged to the nodes (an upper bound: it also
holds the fixed cost of a step), the difference to the particles:

    .venv/bin/python bench/partition_costs.py --scene runs/sand3d.toml --steps 5

One rank; best of ``--repeat`` windows of ``--steps`` steps each, after two warm-up steps.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=Path("runs/sand3d.toml"))
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--implicit-dt", type=float, default=1e-3)
    args = ap.parse_args()

    import numpy as np
    from mpi4py import MPI

    from pnetsim.bench_implicit import _load
    from pnetsim.boundary import Walls
    from pnetsim.config import EnergyConfig
    from pnetsim.integrators import ExplicitIntegrator, ImplicitIntegrator
    from pnetsim.sampling import sample_particles
    from pnetsim.simulation import grid_for_scene

    def step_time(scene, kind, dt):
        grid = grid_for_scene(scene, MPI.COMM_SELF)
        particles, n = sample_particles(scene, grid)
        walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
        integ = kind.from_scene(scene, grid, particles, walls)
        for _ in range(2):
            integ.step(dt)
        best = np.inf
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            for _ in range(args.steps):
                integ.step(dt)
            best = min(best, (time.perf_counter() - t0) / args.steps)
        integ.destroy()
        grid.destroy()
        return best, n, int(np.prod(grid.nodes))

    base = _load(args.scene.resolve(), args.implicit_dt, 1.0)
    base = replace(base, energies={k: EnergyConfig() for k in base.energies})
    first = base.bodies[0]
    c = np.asarray(first.bounds()[0]) + 2.0 * base.domain.dx
    cube = replace(
        first, shape="box", lower=tuple(c), upper=tuple(c + 2.0 * base.domain.dx), center=tuple(c)
    )
    small = replace(base, bodies=(cube,))
    explicit_dt = 0.4 * base.domain.dx / base.wave_speed()
    print(f"{args.scene}: per node and per particle of one step, best of {args.repeat}")
    for name, kind, dt in (
        ("explicit", ExplicitIntegrator, explicit_dt),
        ("implicit", ImplicitIntegrator, args.implicit_dt),
    ):
        t_full, n_full, nodes = step_time(base, kind, dt)
        t_small, n_small, _ = step_time(small, kind, dt)
        per_node = t_small / nodes
        per_particle = (t_full - t_small) / (n_full - n_small)
        print(
            f"  {name}: {n_full} particles {t_full * 1e3:.1f} ms, {n_small} particles "
            f"{t_small * 1e3:.1f} ms, {nodes} nodes: {per_node * 1e9:.1f} ns per node, "
            f"{per_particle * 1e9:.0f} ns per particle, node/particle {per_node / per_particle:.4f}"
        )


if __name__ == "__main__":
    main()
