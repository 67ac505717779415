#!/usr/bin/env python
"""Peak memory of a 3D implicit run against its particle count, extrapolated to 2 M particles.

    .venv/bin/python bench/implicit_memory.py [--ranks 1] [--steps 1] [--energy elastic]
    .venv/bin/python bench/implicit_memory.py --stages sand3d_fine

Runs the ``pnetsim bench implicit`` worker on the 3D sand column at three resolutions
(``sand3d``, ``sand3d_medium``, ``sand3d_fine``: Δx × 1, × 0.8, × ½, so about 2× and 8× the
particles) and prints each run's peak resident set summed over ranks — the explicit warm-up, the
implicit solver (particle arrays, per-particle Hessian blocks, the matrix and GAMG's
hierarchy, numba's and PETSc's own memory) — and the growth from one resolution to the next
per added particle. The last growth, which no fixed cost (interpreter, libraries, compiled
kernels) enters, projects the peak at 2 M particles. The column at rest flows little during
the first steps, so the active grid (nodes with mass) is what the particles cover: the scene
at the resolution of a 2 M-particle run, not a denser or sparser one.

``--stages CASE`` instead runs one case in this process (one rank, NN = ψ) and prints the
resident set after each stage of its first implicit step — particles, integrator, the
matrix pattern (where the Newton matrix is assembled), the first Hessian, the solved step —
with the pattern's size, so the growth per particle can be split by what holds it. PETSc
options in ``PETSC_OPTIONS`` apply (``-pnetsim_matrix_free false``: the assembled matrix).
"""

from __future__ import annotations

import argparse
import resource
import sys
from dataclasses import replace

from pnetsim.bench_implicit import ROOT, SCENES, _launch, _load

CASES = ("sand3d", "sand3d_medium", "sand3d_fine")
TARGET_PARTICLES = 2_000_000
MACHINE_GIB = 24.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ranks", type=int, default=1)
    ap.add_argument("--steps", type=int, default=1, help="timed implicit steps per case")
    ap.add_argument("--energy", default="elastic", help="as pnetsim bench implicit --energy")
    ap.add_argument("--stages", metavar="CASE", help="resident set by stage of one case")
    args = ap.parse_args(argv)
    if args.stages:
        return stages(args.stages)
    records = [_launch(c, args.ranks, args.steps, args.energy, [], []) for c in CASES]
    print(f"peak resident set of a 3D implicit run, {args.ranks} rank(s), energy {args.energy}")
    print(f"{'case':<15}{'particles':>10}{'dofs':>9}{'peak MB':>10}{'growth kB/particle':>20}")
    slope = None
    for i, r in enumerate(records):
        if i:
            prev = records[i - 1]
            slope = (r["peak_rss_bytes"] - prev["peak_rss_bytes"]) / (
                r["particles"] - prev["particles"]
            )
        grow = "" if slope is None else f"{slope / 1e3:.2f}"
        peak = r["peak_rss_bytes"] / 1e6
        print(f"{r['case']:<15}{r['particles']:>10}{r['dofs']:>9}{peak:>10.0f}{grow:>20}")
    last = records[-1]
    projected = last["peak_rss_bytes"] + slope * (TARGET_PARTICLES - last["particles"])
    print(
        f"projected peak at {TARGET_PARTICLES / 1e6:g} M particles: {projected / 2**30:.1f} GiB "
        f"(this machine: {MACHINE_GIB:g} GiB), from the last growth ({slope / 1e3:.2f} kB "
        "per particle)"
    )
    return 0


def _rss_mb() -> tuple[float, float]:
    """(current, peak) resident set of this process, MB."""
    with open("/proc/self/statm") as f:
        current = int(f.read().split()[1]) * resource.getpagesize() / 1e6
    return current, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def stages(case: str) -> int:
    """Resident set after each stage of the first implicit step of ``case`` (one rank)."""
    from mpi4py import MPI

    from pnetsim.assembly.system import ActiveSystem
    from pnetsim.boundary import Walls
    from pnetsim.config import EnergyConfig
    from pnetsim.integrators import ImplicitIntegrator
    from pnetsim.sampling import sample_particles
    from pnetsim.simulation import grid_for_scene

    c = SCENES[case]
    scene = _load(ROOT / c.path, c.dt, c.dx_factor, c.stiffness)
    scene = replace(scene, energies={k: EnergyConfig() for k in scene.energies})
    rows: list[tuple[str, float, float]] = []

    def mark(stage: str) -> None:
        rows.append((stage, *_rss_mb()))

    grid = grid_for_scene(scene, MPI.COMM_SELF)
    mark("grid")
    particles, n = sample_particles(scene, grid)
    mark("particles")
    integ = ImplicitIntegrator.from_scene(
        scene, grid, particles, Walls(grid, scene.boundary, scene.domain.wall_cells)
    )
    mark("integrator")
    build, hessian = ActiveSystem._build_matrix, integ.potential.hessian

    def marked_build(system, *a):
        build(system, *a)
        mark("matrix pattern")

    def marked_hessian(*a):
        first = integ.potential.evaluations["hessian"] == 0
        hessian(*a)
        if first:
            mark("first Hessian")

    ActiveSystem._build_matrix = marked_build
    integ.potential.hessian = marked_hessian
    try:
        integ.step(c.dt)
    finally:
        ActiveSystem._build_matrix = build
    mark("first step (solved)")
    system = integ.system
    if integ.matrix_free:
        matrix = "no matrix (matrix-free Newton systems, -pnetsim_matrix_free)"
    else:
        entries = system.n_pairs * grid.dim * grid.dim
        matrix = f"{system.n_pairs} node pairs, {entries} matrix entries"
    print(
        f"{case}: {n} particles, {system.n_nodes} active nodes, {matrix}; "
        "resident set after each stage:"
    )
    print(f"{'stage':<34}{'current MB':>11}{'peak MB':>9}{'kB/particle':>13}")
    prev = None
    for stage, current, peak in rows:
        grow = "" if prev is None else f"{(current - prev) * 1e3 / n:.2f}"
        print(f"{stage:<34}{current:>11.0f}{peak:>9.0f}{grow:>13}")
        prev = current
    integ.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
