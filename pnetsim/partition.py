"""Subdomains: which axes the DMDA splits, and cuts of equal particle work.

``process_grid`` decides from the scene which axes PETSc may split. Not gravity's: particles
settle on the floor, so slabs stacked vertically would leave the upper ranks idle. In 3D, not
the axis along which the bodies travel either, where another is left to split: a snowball
thrown along x crosses any cut across x, while a cut along its plane of symmetry keeps half
of it on each side for the whole run. The command line (``-da_processors_x/y/z``) overrides
both.

PETSc cuts each split axis of the DMDA into slabs of near-equal node counts. MPM's work is
per particle (the transfers, the stress or energy, the Newton product) and bodies fill a
small part of the box, so equal node counts can leave one rank most of the particles:
sand3d's column, centred on the cut, put 61.5 % of them on rank 0 of 2. ``balance`` keeps
the process grid and moves the cuts of each split axis ``a`` to the quantiles of the cost
of its node slabs,

    w_a[n] = #particles whose base node has coordinate n on a + NODE_COST · (nodes in slab n),

so each of the P_a slabs carries about 1/P_a of Σ w_a (each at least ``STENCIL_WIDTH`` nodes
wide, as the DMDA requires). The axes are balanced one at a time, from the marginal costs:
exact for one split axis, approximate where several are split. The cuts are decided at
the start of a run (and of a restart) from the particles then, and again at any frame where
the busiest rank's work exceeds ``-pnetsim_rebalance`` times the mean (``Simulation``;
docs/scenes.md, "Ranks and subdomains").

``-pnetsim_partition particles|uniform`` chooses these cuts (the default) or PETSc's.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from pnetsim.config import BodyConfig, Scene
from pnetsim.errors import OptionsError
from pnetsim.grid import STENCIL_WIDTH, Grid
from pnetsim.migration import migrate
from pnetsim.particles import ParticleSet
from pnetsim.petsc_options import option_choice

PARTITION_OPTION = "pnetsim_partition"
PARTITIONS = ("particles", "uniform")
REBALANCE_OPTION = "pnetsim_rebalance"
#: Re-cut at a frame where the busiest rank carries this many times the mean work: a re-cut
#: builds a new grid and integrator (a Newton matrix's preallocation, its solvers' set-up),
#: worth it for a lasting imbalance, not for a cut's granularity (sand3d's 53.8 % is 1.08).
REBALANCE = 1.2
#: A grid node's share of a step's work, in particles: its clearing, grid update and active
#: scan against a particle's transfers and stress (``bench/partition_costs.py``).
NODE_COST = 1.0 / 64.0
#: An axis is the bodies' travel axis where their centre of mass, at its initial velocity,
#: crosses at least this fraction of the domain during the run, and twice as far as along
#: the other horizontal axis.
TRAVEL_FRACTION = 0.1


def _body_mass(scene: Scene, body: BodyConfig) -> float:
    if body.shape == "box":
        volume = float(np.prod(np.subtract(body.upper, body.lower)))
    else:
        volume = 4.0 / 3.0 * np.pi * body.radius**3 if scene.dim == 3 else np.pi * body.radius**2
    return scene.materials[body.material].rho * volume


def process_grid(scene: Scene, ranks: int) -> list[int]:
    """Per axis, 1 (kept whole) or ``PETSc.DECIDE``: gravity's axis, and in 3D the bodies'
    travel axis (``TRAVEL_FRACTION``) where the remaining one has room for ``ranks`` slabs."""
    procs = [PETSc.DECIDE] * scene.dim
    g = np.abs(scene.integrator.gravity)
    if g.max() == 0:
        return procs
    down = int(np.argmax(g))
    procs[down] = 1
    free = [a for a in range(scene.dim) if a != down]
    if len(free) != 2 or ranks == 1 or not scene.bodies:
        return procs
    mass = np.array([_body_mass(scene, b) for b in scene.bodies])
    velocity = np.array([b.velocity for b in scene.bodies])
    travel = np.abs(mass @ velocity / mass.sum()) * scene.end_time / np.asarray(scene.domain.size)
    along, across = sorted(free, key=lambda a: -travel[a])
    room = scene.domain.cells[across] + 1 >= STENCIL_WIDTH * ranks
    if travel[along] >= max(TRAVEL_FRACTION, 2.0 * travel[across]) and room:
        procs[along] = 1
    return procs


def partition_choice() -> str:
    """The value of ``-pnetsim_partition`` (default ``particles``); any other is an error."""
    return option_choice(PARTITION_OPTION, PARTITIONS)


def balanced_counts(cost: np.ndarray, parts: int, min_width: int = STENCIL_WIDTH) -> np.ndarray:
    """Node counts of ``parts`` consecutive slabs whose summed ``cost`` is closest to equal:
    slab j starts where the cost before it is nearest j/parts of the total, at least
    ``min_width`` nodes after the previous start and leaving ``min_width`` per later slab."""
    n = len(cost)
    if parts * min_width > n:
        raise ValueError(f"{parts} slabs of at least {min_width} nodes do not fit in {n} nodes")
    cum = np.cumsum(cost, dtype=np.float64)
    starts = [0]
    for j in range(1, parts):
        target = cum[-1] * j / parts
        s = int(np.searchsorted(cum, target))  # cum[s − 1] < target ≤ cum[s]
        before = cum[s - 1] if s > 0 else 0.0
        start = s if target - before <= cum[min(s, n - 1)] - target else s + 1
        start = min(max(start, starts[-1] + min_width), n - (parts - j) * min_width)
        starts.append(start)
    return np.diff([*starts, n])


def particle_costs(grid: Grid, particles: ParticleSet) -> list[np.ndarray]:
    """Per axis, ``w_a`` above summed over the ranks. Collective."""
    base = grid.base_nodes(particles.x)
    costs = []
    for axis, nodes in enumerate(grid.nodes):
        local = np.bincount(base[:, axis], minlength=nodes).astype(np.float64)
        total = np.empty_like(local)
        grid.comm.Allreduce(local, total, op=MPI.SUM)
        slab = np.prod(grid.nodes) // nodes
        costs.append(total + NODE_COST * slab)
    return costs


def balanced_ranges(grid: Grid, particles: ParticleSet) -> tuple[tuple[int, ...], ...]:
    """Per axis, the node counts of the slabs that share ``w_a`` out evenly on the grid's
    process grid. Collective."""
    costs = particle_costs(grid, particles)
    return tuple(
        tuple(int(c) for c in balanced_counts(cost, procs)) if procs > 1 else (nodes,)
        for cost, procs, nodes in zip(costs, grid.proc_sizes, grid.nodes, strict=True)
    )


def balance(grid: Grid, particles: ParticleSet) -> tuple[Grid, ParticleSet]:
    """The grid with its cuts at the particles' quantiles (same process grid, same options
    prefix) and the particles migrated to it; ``grid`` itself where the cuts do not move or
    ``-pnetsim_partition uniform`` is set. A replaced ``grid`` is destroyed. Collective."""
    if partition_choice() == "uniform" or grid.comm.size == 1:
        return grid, particles
    ranges = balanced_ranges(grid, particles)
    if ranges == grid.ownership_ranges:
        return grid, particles
    balanced = Grid(
        grid.cells,
        grid.dx,
        comm=grid.da.getComm(),
        options_prefix=grid.options_prefix,
        ownership_ranges=ranges,
    )
    grid.destroy()
    particles, _ = migrate(particles, balanced)
    return balanced, particles


def imbalance(grid: Grid, particles: ParticleSet) -> float:
    """The busiest rank's work over the mean, work = particles + ``NODE_COST`` · owned nodes
    (1 on one rank). Collective."""
    nodes = np.prod(np.subtract(grid.owned.stop, grid.owned.start))
    work = np.array(grid.comm.allgather(len(particles) + NODE_COST * float(nodes)))
    return float(work.max() / work.mean())


def rebalance_threshold() -> float:
    """``-pnetsim_rebalance R``: re-cut at a frame where ``imbalance`` exceeds R ≥ 1 (default
    ``REBALANCE``; 0 never re-cuts, nor does ``-pnetsim_partition uniform``). Read before a run
    writes anything; a value in (0, 1), or not a number, is an ``OptionsError``."""
    opts = PETSc.Options()
    try:
        value = opts.getReal(REBALANCE_OPTION, REBALANCE)
    except PETSc.Error:
        value = None
    if value is None or not (value == 0 or value >= 1):
        raise OptionsError(
            f"-{REBALANCE_OPTION}: must be 0 (never) or a ratio of at least 1 of the busiest "
            f"rank's work to the mean, got {opts.getString(REBALANCE_OPTION)!r}"
        )
    return 0.0 if partition_choice() == "uniform" else value
