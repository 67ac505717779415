"""``pnetsim bench implicit``: the implicit step against the explicit one, side by side.

For each deck scene (``runs/sand2d.toml`` at Δt = 1e-3, ``runs/snow2d.toml`` at 1e-3,
``runs/metal2d_stiff.toml`` at 1e-2), one worker process (``mpiexec -n RANKS``) builds the
scene's particles once and times, on the same particles and machine:

* the explicit step at the explicit integrator's largest stable Δt (the scene's CFL limit);
* the implicit step at the deck's Δt, from the same initial state, for ``--steps`` steps.

It prints K = (wall time of one implicit step) / (one explicit step), the ratio of wall time
per simulated second (explicit at its limit / implicit; > 1 means implicit is faster), the mean
F₀ iterations per step and the most in one step (``fpmax``), Newton iterations per solve, KSP
iterations per Newton iteration, objective evaluations (line search) per Newton iteration, the
median F₀ contraction factor, the share of plastic particles whose F₀ yields (``yld``, averaged
over the expansion points: where a network energy runs), the cutbacks (steps that failed and
were retried), the growth of peak memory per particle once the implicit solver exists (matrix,
blocks, work arrays: kB/p), and the wall-time split by stage; ``mat``: how often the matrix and
its pattern were rebuilt in the timed steps (each time the active set changed; 0 matrix-free,
where nothing is assembled); ``cfl``: the implicit CFL number c Δt / Δx, which picks the Newton
matrix (``op``: ``mf`` applied matrix-free with Jacobi-CG, ``aij`` assembled for GAMG or, in
2D above c Δt / Δx = 250, the lagged Cholesky factorization; ``-pnetsim_matrix_free``). A
case whose integrator warned that its F₀ tolerance allows a strain error above a material's
yield strain (its result is then not faithful: runs/experiments, metal2d_stiff) gets the
warning printed under the table.
Extra cases: ``sand2d_coarse`` and ``sand2d_fine`` (Δx doubled and halved, 10 steps: KSP
iterations at three resolutions), ``sand3d`` (run it at ``--ranks 1`` and ``2`` for the
2-rank speedup), ``snow2d_impact`` (100 steps: the ball's impact and compaction, which the
default 40 steps of flight and landing leave out), ``sand3d_medium``/``sand3d_fine`` (Δx ×
0.8 and × ½: memory against particle count, ``bench/implicit_memory.py``), ``snow3d``,
``snow3d_impact`` (50 steps: the snowball's flight, impact and compaction, where the F₀ and
CG iterations per step grow), ``metal3d``, ``metal2d`` (``runs/metal2d.toml``, E = 1e7, at
Δt = 1e-3) and ``metal2d_e3``/``metal2d_e10`` (its E and yield stress × 3 and × 10: c Δt / Δx
51 and 94, around the end of the 2D matrix-free default), ``metal3d_e10`` and
``metal3d_e100`` (metal3d's × 10 and × 100: 29 and 93, the 3D one), ``metal2d_stiff_fine``
(Δx halved, 4 steps: the 2D direct solver near its grid-size limit). The JSON record also has
the peak resident set summed over ranks.
PETSc options (e.g. ``-snes_type qn``) go to every implicit worker: a design is
mostly options once the callbacks exist. ``--energy elastic|condensed|random|FILE.pt`` sets every
plastic material's energy (``condensed``: von Mises materials get their exact one-step
potential, others NN = ψ; ``random``: the architecture of the model the scene names (the
default one where it names none) with random weights, for its cost; its F₀ loop says nothing
about a trained one). ``--set KEY=VALUE``
overrides an ``[integrator]`` key; ``--set mu_s=F`` sets μ_s = F·μ on every relaxed energy.

``--repeat N`` runs N workers per case, in rounds over the cases, and prints the medians of
the step times, K and the ratio, with the ratio's range: one worker's explicit step time moves
by 10–15 % from process to process here (bench/README.md, "Caveat"), so a ratio near 1 needs
several.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import typing
from pathlib import Path
from typing import Literal, NamedTuple

from pnetsim.errors import ERROR_PREFIX, PnetsimError, worker_reason

ROOT = Path(__file__).resolve().parents[1]


class BenchCase(NamedTuple):
    """A bench case: scene file, implicit Δt, implicit steps timed (after one warm-up step),
    explicit steps, a factor on the scene's Δx (``sand2d_coarse``, ``sand2d_fine``: the KSP
    iterations at three resolutions) and one on every material's E and yield stress
    (``metal2d_e3``, ``metal2d_e10``, ``metal3d_e10``, ``metal3d_e100``: the same yield strain
    at a higher implicit CFL number, where the matrix-free default ends). ``warm_up_on_copy``:
    the warm-up step runs on a copy of the particles, so the timed steps start from the
    scene's first (metal2d_stiff: its first step is the impact, the costliest)."""

    path: str
    dt: float
    steps: int
    explicit_steps: int
    dx_factor: float = 1.0
    stiffness: float = 1.0
    warm_up_on_copy: bool = False


SCENES = {
    "sand2d": BenchCase("runs/sand2d.toml", 1e-3, 40, 200),
    "snow2d": BenchCase("runs/snow2d.toml", 1e-3, 40, 200),
    "snow2d_impact": BenchCase("runs/snow2d.toml", 1e-3, 100, 200),
    "metal2d_stiff": BenchCase("runs/metal2d_stiff.toml", 1e-2, 10, 200, warm_up_on_copy=True),
    "metal2d_stiff_fine": BenchCase(
        "runs/metal2d_stiff.toml", 1e-2, 4, 50, dx_factor=0.5, warm_up_on_copy=True
    ),
    "metal2d": BenchCase("runs/metal2d.toml", 1e-3, 20, 200),
    "metal2d_e3": BenchCase("runs/metal2d.toml", 1e-3, 20, 200, stiffness=3.0),
    "metal2d_e10": BenchCase("runs/metal2d.toml", 1e-3, 20, 200, stiffness=10.0),
    "sand2d_coarse": BenchCase("runs/sand2d.toml", 1e-3, 40, 200, dx_factor=2.0),
    "sand2d_fine": BenchCase("runs/sand2d.toml", 1e-3, 10, 50, dx_factor=0.5),
    "sand3d": BenchCase("runs/sand3d.toml", 1e-3, 5, 20),
    "sand3d_medium": BenchCase("runs/sand3d.toml", 1e-3, 2, 5, dx_factor=0.8),
    "sand3d_fine": BenchCase("runs/sand3d.toml", 1e-3, 2, 5, dx_factor=0.5),
    "snow3d": BenchCase("runs/snow3d.toml", 1e-3, 5, 20),
    "snow3d_impact": BenchCase("runs/snow3d.toml", 1e-3, 50, 20),
    "metal3d": BenchCase("runs/metal3d.toml", 1e-3, 5, 20),
    "metal3d_e10": BenchCase("runs/metal3d.toml", 1e-3, 4, 10, stiffness=10.0),
    "metal3d_e100": BenchCase("runs/metal3d.toml", 1e-3, 4, 10, stiffness=100.0),
}
DEFAULT_CASES = ("sand2d", "snow2d", "metal2d_stiff")


def _load(path: Path, dt: float, dx_factor: float, stiffness: float = 1.0):
    """The scene at the implicit Δt, on a grid ``dx_factor`` times coarser (bodies kept clear
    of a thicker wall layer; a body resting on the floor stays on it), every material's E and
    yield stress times ``stiffness`` (the yield strain kept, so a trained model rescales)."""
    import tomllib

    from pnetsim.config import scene_from_dict

    data = tomllib.loads(path.read_text())
    data["integrator"].update(type="implicit", dt=dt)
    for material in data["materials"].values():
        for key in ("E", "yield_stress"):
            if key in material:
                material[key] *= stiffness
    if dx_factor != 1.0:
        dom = data["domain"]
        old_floor = dom.get("wall_cells", 3) * dom["dx"]
        dom["dx"] *= dx_factor
        floor = dom.get("wall_cells", 3) * dom["dx"]
        for body in data["bodies"]:
            if "lower" not in body:
                continue
            if abs(body["lower"][-1] - old_floor) < 1e-12 or body["lower"][-1] < floor:
                # a body resting on the floor keeps resting on the new floor
                body["upper"][-1] += floor - body["lower"][-1]
                body["lower"][-1] = floor
    return scene_from_dict(data, source=path.read_text(), base_dir=path.parent)


def median_seconds(fn, repeat: int, warmup: bool = True) -> float:
    """The median wall time of ``repeat`` calls of ``fn`` (after one untimed call, unless
    ``warmup`` is false), for the scripts in ``bench/`` that time parts of a step."""
    if warmup:
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def elastic_case(case: str, comm):
    """A bench case's implicit integrator with NN = ψ for every plastic material, on ``comm``:
    ``(integrator, scene, particle count)`` (the scene at the case's implicit Δt), for the
    scripts in ``bench/`` that time its parts. The caller destroys the integrator and
    ``integrator.grid``."""
    from dataclasses import replace

    from pnetsim.boundary import Walls
    from pnetsim.config import EnergyConfig
    from pnetsim.integrators import ImplicitIntegrator
    from pnetsim.simulation import distribute

    c = SCENES[case]
    scene = _load(ROOT / c.path, c.dt, c.dx_factor, c.stiffness)
    scene = replace(scene, energies={k: EnergyConfig() for k in scene.energies})
    grid, particles, n = distribute(scene, comm)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    return ImplicitIntegrator.from_scene(scene, grid, particles, walls), scene, n


def _overrides(pairs: list[str], config) -> dict:
    """``KEY=VALUE`` pairs for ``[integrator]`` keys of ``config`` (an ``IntegratorConfig``),
    typed like the field's default; a value outside a field's choices, or a key that is not
    a number or a choice, is a ``ValueError`` (``nesting='"solve"'`` would otherwise run as
    neither nesting's name)."""
    hints = typing.get_type_hints(type(config))
    settable = [k for k in hints if k not in ("type", "gravity")]  # not numbers or choices
    out = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if key not in settable:
            raise ValueError(
                f"--set {pair!r}: not a settable [integrator] key ({', '.join(settable)})"
            )
        choices = typing.get_args(hints[key]) if typing.get_origin(hints[key]) is Literal else ()
        if choices and value not in choices:
            raise ValueError(f"--set {key}: one of {', '.join(choices)}, got {value!r}")
        try:
            out[key] = type(getattr(config, key))(value)
        except ValueError:
            raise ValueError(f"--set {key}: not a number: {value!r}") from None
    return out


def check_sets(sets: list[str]) -> None:
    """Validate ``--set`` pairs (``mu_s=F`` or ``[integrator]`` keys) before any worker runs:
    a ``ValueError`` names the bad one."""
    from pnetsim.config import IntegratorConfig

    for pair in (p for p in sets if p.startswith("mu_s=")):
        try:
            if not float(pair.partition("=")[2]) >= 0.0:
                raise ValueError
        except ValueError:
            raise ValueError(f"--set {pair!r}: mu_s is a factor ≥ 0 on μ") from None
    _overrides([p for p in sets if not p.startswith("mu_s=")], IntegratorConfig())


def random_like(model, config) -> Path:
    """A random-weight network file for ``model`` with the architecture of the model file
    ``config`` (an ``EnergyConfig``) names, or the default architecture where it names none."""
    from pnetsim.nn import load_energy, random_energy

    arch = load_energy(config.network, model).metadata["architecture"] if config.network else {}
    return random_energy(
        model,
        Path(tempfile.mkdtemp()) / f"{model.name}.pt",
        **{k: arch[k] for k in ("hidden", "layers", "activation") if k in arch},
    )


def warm_up_on_copy(scene, grid, particles, walls, dt: float):
    """One implicit step on a copy of ``particles`` (compilation, the solvers' first set-up),
    which it leaves untouched, so that a timed integrator built after it starts from their
    state. Returns the stepped copy. Collective."""
    import numpy as np

    from pnetsim.integrators import ImplicitIntegrator

    warm = ImplicitIntegrator.from_scene(
        scene, grid, particles.take(np.arange(len(particles))), walls
    )
    try:
        warm.step(dt)
        return warm.particles
    finally:
        warm.destroy()


def _worker(
    case: str, steps: int | None, energy: str | None, sets: list[str], petsc_args: list[str]
) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import petsc4py

    petsc4py.init([sys.argv[0], *petsc_args])
    from dataclasses import replace

    import numpy as np
    from mpi4py import MPI

    from pnetsim import log
    from pnetsim.boundary import Walls
    from pnetsim.config import EnergyConfig
    from pnetsim.constitutive import VonMises
    from pnetsim.errors import SimulationError
    from pnetsim.integrators import ExplicitIntegrator, ImplicitIntegrator
    from pnetsim.simulation import distribute

    c = SCENES[case]
    n_implicit, n_explicit = steps or c.steps, c.explicit_steps
    scene = _load(ROOT / c.path, c.dt, c.dx_factor, c.stiffness)
    mu_s_factor = [float(p.partition("=")[2]) for p in sets if p.startswith("mu_s=")]
    sets = [p for p in sets if not p.startswith("mu_s=")]
    scene = replace(
        scene, integrator=replace(scene.integrator, **_overrides(sets, scene.integrator))
    )
    dt_implicit = scene.integrator.dt  # ``--set dt=`` is the step the timed window takes
    if energy is not None:
        energies = {}
        for name in scene.material_names:
            model = scene.materials[name]
            if not model.is_plastic:
                continue
            if energy == "condensed":  # von Mises's exact one-step potential; NN = ψ elsewhere
                energies[name] = EnergyConfig(condensed=isinstance(model, VonMises))
                continue
            if energy == "random":  # the architecture the scene ships, random weights: cost only
                network = random_like(model, scene.energies.get(name, EnergyConfig()))
            else:
                network = None if energy == "elastic" else Path(energy)
            energies[name] = EnergyConfig(network=network)
        scene = replace(scene, energies=energies)
    if mu_s_factor:  # μ_s = factor × μ on every relaxed energy
        energies = dict(scene.energies)
        for name in scene.material_names:
            model, config = scene.materials[name], energies.get(name, EnergyConfig())
            if model.is_plastic and not config.condensed:
                energies[name] = replace(config, mu_s=mu_s_factor[-1] * model.mu)
        scene = replace(scene, energies=energies)
    comm = MPI.COMM_WORLD
    grid, particles, n_total = distribute(scene, comm)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)

    def timed(integ, dt, n, warmup):
        for _ in range(warmup):
            integ.step(dt)
        log.WALL.clear()
        comm.Barrier()
        t0 = time.perf_counter()
        for _ in range(n):
            integ.step(dt)
        comm.Barrier()
        return comm.allreduce(time.perf_counter() - t0, op=MPI.MAX) / n

    dt_explicit = scene.stable_dt()
    explicit = ExplicitIntegrator.from_scene(
        scene, grid, particles.take(np.arange(len(particles))), walls
    )
    t_explicit = timed(explicit, dt_explicit, n_explicit, 20)
    explicit.destroy()

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t_implicit, failure = float("nan"), None
    if c.warm_up_on_copy:  # before the timed integrator exists: their peaks do not add up
        try:
            warm_up_on_copy(scene, grid, particles, walls, dt_implicit)
        except SimulationError as exc:
            failure = str(exc)
    implicit = ImplicitIntegrator.from_scene(scene, grid, particles, walls)
    evals0, rebuilds0 = dict(implicit.potential.evaluations), 0
    yield0 = dict(implicit.potential.yielding)
    try:
        if failure is None and not c.warm_up_on_copy:
            implicit.step(dt_implicit)  # warm-up: compilation, first GAMG set-up
            implicit.stats.update(dict.fromkeys(implicit.stats, 0))
            implicit.contraction.clear()
            implicit.fixed_point_counts.clear()
            evals0 = dict(implicit.potential.evaluations)
            yield0 = dict(implicit.potential.yielding)
            rebuilds0 = implicit.system.rebuilds
        if failure is None:
            t_implicit = timed(implicit, dt_implicit, n_implicit, 0)
    except SimulationError as exc:  # a design that cannot converge is a result, not a crash
        t_implicit, failure = float("nan"), str(exc)
    s = implicit.stats
    evals = {k: implicit.potential.evaluations[k] - evals0[k] for k in evals0}
    contraction = comm.allgather(implicit.contraction)[0]
    tally = {
        k: comm.allreduce(v - yield0[k], op=MPI.SUM) for k, v in implicit.potential.yielding.items()
    }
    stages = {k: comm.allreduce(v, op=MPI.MAX) / n_implicit for k, v in log.WALL.items()}
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0  # KiB on Linux
    memory = comm.allreduce(1024.0 * grown, op=MPI.SUM) / n_total
    peak = comm.allreduce(1024.0 * resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, op=MPI.SUM)
    warnings = implicit.tolerance_warnings[-1:]  # the last: U grew to it
    if implicit.solver_warning is not None:
        warnings.append(implicit.solver_warning)
    if comm.rank == 0:
        newton = max(s["newton"], 1)
        print(
            RECORD_PREFIX
            + json.dumps(
                {
                    "case": case,
                    "steps": n_implicit,
                    "ranks": comm.size,
                    "particles": n_total,
                    "dofs": implicit.system.n_nodes * grid.dim,
                    "dt_implicit": dt_implicit,
                    "dt_explicit": dt_explicit,
                    "implicit_cfl": implicit.implicit_cfl(),
                    "matrix_free": implicit.matrix_free,
                    "t_implicit": t_implicit,
                    "t_explicit": t_explicit,
                    "K": t_implicit / t_explicit,
                    "speed_ratio": (t_explicit / dt_explicit) / (t_implicit / dt_implicit),
                    "fixed_point": s["fixed_point"] / n_implicit,
                    "fixed_point_max": max(implicit.fixed_point_counts, default=0),
                    "newton_per_solve": s["newton"] / max(s["fixed_point"], 1),
                    "ksp_per_newton": s["ksp"] / newton,
                    "objective_per_newton": evals["objective"] / newton,
                    "contraction": float(np.median(contraction)) if contraction else None,
                    "yielding": tally["yielding"] / tally["relaxed"] if tally["relaxed"] else None,
                    "cutbacks": s["cutbacks"],
                    "rebuilds": implicit.system.rebuilds - rebuilds0,
                    "stages": stages,
                    "failure": failure,
                    "warning": "; ".join(warnings) or None,
                    "bytes_per_particle": memory,
                    "peak_rss_bytes": peak,
                }
            )
        )
    implicit.destroy()
    grid.destroy()


#: Marks the worker's one result line among whatever else PETSc options make it print.
RECORD_PREFIX = "pnetsim-bench-record: "


#: ``--energy`` values that name no file (``_worker``).
ENERGY_KEYWORDS = ("elastic", "condensed", "random")


def _launch(case: str, ranks: int, steps, energy, sets, petsc_args: list[str]) -> dict:
    mpiexec = shutil.which("mpiexec") or "mpiexec"
    cmd = [mpiexec, "--oversubscribe", "-n", str(ranks), sys.executable, "-m",
           "pnetsim.bench_implicit", "--worker", case]  # fmt: skip
    if steps:
        cmd += ["--steps", str(steps)]
    if energy:
        cmd += ["--energy", energy]
    for pair in sets:
        cmd += ["--set", pair]
    cmd += ["--", *petsc_args]
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")  # fmt: skip
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    record, solver_output = split_worker_output(res.stdout)
    if res.returncode != 0 or record is None:
        raise PnetsimError(f"bench implicit: the {case} worker failed: {worker_reason(res)}")
    record["solver_output"] = solver_output
    return record


def split_worker_output(stdout: str) -> tuple[dict | None, str]:
    """A worker's record (the line marked ``RECORD_PREFIX``) and everything else it printed:
    what PETSc options such as ``-log_view`` or ``-snes_monitor`` asked for."""
    record, rest = None, []
    for line in stdout.splitlines():
        if line.startswith(RECORD_PREFIX):
            record = json.loads(line.removeprefix(RECORD_PREFIX))
        else:
            rest.append(line)
    return record, "\n".join(rest).strip("\n")


#: The record entries ``summarize_runs`` takes the median of over repeated runs.
MEDIAN_KEYS = ("t_implicit", "t_explicit", "K", "speed_ratio")


def summarize_runs(runs: list[dict]) -> dict:
    """One case's worker runs as one record: the run of median K (its iteration counts, stages
    and memory) with the medians of the step times, K and the ratio over all runs, the ratio's
    ``ratio_range`` (min, max) and ``ratio_of_minima``, the ratio the least disturbed implicit
    and explicit step times give (a busy machine only ever slows a step down, so each minimum
    is the closest to a quiet one). A failed run makes the record that run's. One run is
    returned as it is, with a range of one value."""
    failed = [r for r in runs if r["failure"]]
    if failed:
        return failed[0] | {
            "ratio_range": (math.nan, math.nan), "ratio_of_minima": math.nan, "runs": len(runs)
        }  # fmt: skip
    middle = sorted(runs, key=lambda r: r["K"])[(len(runs) - 1) // 2]
    ratios = [r["speed_ratio"] for r in runs]
    medians = {k: statistics.median(r[k] for r in runs) for k in MEDIAN_KEYS}
    steps = middle["dt_implicit"] / middle["dt_explicit"]  # explicit steps per implicit one
    of_minima = steps * min(r["t_explicit"] for r in runs) / min(r["t_implicit"] for r in runs)
    return middle | medians | {
        "ratio_range": (min(ratios), max(ratios)), "ratio_of_minima": of_minima, "runs": len(runs)
    }  # fmt: skip


def run_implicit_benchmark(
    cases: tuple[str, ...] = DEFAULT_CASES,
    ranks: int | tuple[int, ...] = 1,
    steps: int | None = None,
    energy: str | None = None,
    petsc_args: list[str] | None = None,
    sets: list[str] | None = None,
    repeat: int = 1,
) -> list[dict]:
    """Run the workers (``repeat`` rounds over ``cases`` at each rank count of ``ranks``) and
    print a table per rank count (and the stage split), then, for several rank counts, each
    case's speedup over the first. Returns one record per case and rank count
    (``summarize_runs``, with ``ranks``)."""
    petsc_args, sets = petsc_args or [], sets or []
    counts = (ranks,) if isinstance(ranks, int) else tuple(ranks)
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    check_sets(sets)
    rounds = [  # round after round over the cases: a slow minute hits every case alike
        {
            (case, n): _launch(case, n, steps, energy, sets, petsc_args)
            for case in cases
            for n in counts
        }
        for _ in range(repeat)
    ]
    records = []
    for n in counts:
        table = [summarize_runs([rnd[case, n] for rnd in rounds]) | {"ranks": n} for case in cases]
        _print_table(table, n, energy, sets, petsc_args, repeat)
        records += table
    if len(counts) > 1:
        _print_speedups(rounds, cases, counts)
    return records


def _print_speedups(rounds: list[dict], cases: tuple[str, ...], counts: tuple[int, ...]) -> None:
    """Per case and rank count, t(counts[0] ranks) / t(n ranks) of the implicit and the
    explicit step, each from one round (the two runs minutes apart at most): median, range."""
    print(f"\nspeedup over {counts[0]} rank(s), per round: median [min, max] of {len(rounds)}")
    for case in cases:
        for n in counts[1:]:
            parts = []
            for key, what in (("t_implicit", "implicit"), ("t_explicit", "explicit")):
                ratios = [rnd[case, counts[0]][key] / rnd[case, n][key] for rnd in rounds]
                parts.append(
                    f"{what} {statistics.median(ratios):.2f} [{min(ratios):.2f}, {max(ratios):.2f}]"
                )
            print(f"  {case} at {n} ranks: {', '.join(parts)}")


def _print_table(
    records: list[dict], ranks: int, energy, sets: list[str], petsc_args: list[str], repeat: int
) -> None:
    """The table of one rank count's records, then their stage split."""
    for r in records:  # e.g. -log_view: before the table, so the table stays last
        if r["solver_output"]:
            print(f"==== {r['case']}: output of the PETSc options ====\n{r['solver_output']}\n")
    repeated = (
        f"; {repeat} worker runs per case: median times, K and ratio, the ratio's range in "
        f"brackets, then the ratio of the minimum step times"
        if repeat > 1
        else ""
    )
    print(
        f"implicit vs explicit, {ranks} rank(s); energy {energy or 'as in the scene'}; "
        f"[integrator] {' '.join(sets) or '(defaults)'}; "
        f"options: {' '.join(petsc_args) or '(defaults)'}{repeated}"
    )
    head = (f"{'scene':<14}{'particles':>9}{'dofs':>7}{'steps':>6}{'dt_imp':>8}{'dt_exp':>10}"
            f"{'t_imp ms':>9}{'t_exp ms':>9}{'K':>7}{'ratio':>7}{'fp/st':>6}{'fpmax':>6}"
            f"{'nt/fp':>6}{'ksp/nt':>7}{'obj/nt':>7}{'contr':>6}{'yld':>5}{'cut':>4}{'kB/p':>8}{'mat':>5}{'cfl':>9}"
            f"{'op':>4}")  # fmt: skip
    print(head)
    for r in records:
        contraction = f"{r['contraction']:.2f}" if r["contraction"] is not None else "-"
        yielding = f"{r['yielding']:.2f}" if r.get("yielding") is not None else "-"
        print(
            f"{r['case']:<14}{r['particles']:>9}{r['dofs']:>7}{r['steps']:>6}"
            f"{r['dt_implicit']:>8.1e}"
            f"{r['dt_explicit']:>10.2e}{1e3 * r['t_implicit']:>9.1f}{1e3 * r['t_explicit']:>9.2f}"
            f"{r['K']:>7.1f}{r['speed_ratio']:>7.2f}{r['fixed_point']:>6.1f}"
            f"{r['fixed_point_max']:>6}"
            f"{r['newton_per_solve']:>6.1f}{r['ksp_per_newton']:>7.1f}"
            f"{r['objective_per_newton']:>7.1f}{contraction:>6}{yielding:>5}{r['cutbacks']:>4}"
            f"{r['bytes_per_particle'] / 1e3:>8.1f}{r['rebuilds']:>5}"
            f"{r['implicit_cfl']:>9.3g}{'mf' if r['matrix_free'] else 'aij':>4}"
            + (
                f"  [{r['ratio_range'][0]:.2f}, {r['ratio_range'][1]:.2f}]"
                f" min {r['ratio_of_minima']:.2f}"
                if repeat > 1
                else ""
            )
        )
        if r["failure"]:
            print(f"  {r['case']} failed: {r['failure']}")
        if r["warning"]:  # the step's solution is not faithful (docs/scenes.md, tolerance)
            print(f"  {r['case']} warned: {r['warning']}")
    print("\nwall ms per implicit step by stage (nested stages count in their parents):")
    for r in records:
        split = ", ".join(
            f"{k.removeprefix('pnetsim: ')} {1e3 * v:.1f}" for k, v in sorted(r["stages"].items())
        )
        print(f"  {r['case']}: {split}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", required=True)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--energy")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("petsc", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    rest = a.petsc[1:] if a.petsc[:1] == ["--"] else a.petsc
    try:
        _worker(a.worker, a.steps, a.energy, a.set, rest)
    except PnetsimError as exc:  # a bad model file, a refused option: every rank alike
        from mpi4py import MPI

        if MPI.COMM_WORLD.rank == 0:
            print(f"{ERROR_PREFIX}{exc}", file=sys.stderr, flush=True)
        sys.exit(2)
