"""``pnetsim`` command line: a thin layer over the library.

    mpiexec -n 2 pnetsim run runs/elastic2d.toml --out out/elastic2d -log_view
    pnetsim bench explicit
    pnetsim compare RUN_A RUN_B
    pnetsim render RUN --field speed

Options that argparse does not know and that start with a single dash go to PETSc's options
database (``-log_view``, ``-da_processors_x 2``, later ``-snes_*``/``-ksp_*``/``-pc_*``), which is
initialised before anything else; when any are given, PETSc reports those nobody used at exit.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pnetsim",
        allow_abbrev=False,
        description="Elastoplastic MPM (PlasticityNet) on PETSc. PETSc options (-log_view, ...) "
        "may follow any command.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", allow_abbrev=False, help="run a scene")
    run.add_argument("scene", type=Path, help="scene file (TOML, see docs/scenes.md)")
    run.add_argument("--out", type=Path, help="output directory (default: out/<scene name>)")
    run.add_argument("--integrator", choices=("explicit", "implicit"), help="override the scene")
    run.add_argument("--dt", type=float, help="time step, s (overrides the scene)")
    run.add_argument("--end-time", type=float, help="end time, s (overrides the scene)")
    run.add_argument("--steps", type=int, help="stop after N steps instead of at the end time")
    run.add_argument(
        "--restart",
        type=Path,
        metavar="DIR",
        help="continue the run in DIR from its last checkpoint (output goes to DIR)",
    )
    run.add_argument(
        "--force",
        action="store_true",
        help="replace an existing run in --out (only pnetsim's own files are removed)",
    )
    run.add_argument(
        "--progress",
        choices=("auto", "live", "log", "none"),
        default="auto",
        help="live line, one line per frame, or nothing (auto: live on a terminal, except "
        "under mpiexec, whose ranks always see a pseudo-terminal)",
    )
    run.add_argument("--quiet", action="store_true", help="same as --progress none")

    bench = sub.add_parser("bench", allow_abbrev=False, help="throughput benchmarks")
    bench.add_argument("what", choices=("explicit", "implicit"))
    bench.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    bench.add_argument(
        "--cases", help="comma-separated subset, e.g. 2d-sand,3d-metal (implicit: sand2d,...)"
    )
    bench.add_argument(
        "--ranks",
        default="1",
        help="implicit: MPI ranks per worker, or several (1,2): each round runs every case at "
        "each, and the speedups over the first are printed",
    )
    bench.add_argument("--steps", type=int, help="implicit: steps timed per scene")
    bench.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="implicit: worker runs per case, in rounds over the cases; prints the medians "
        "and the ratio's range",
    )
    bench.add_argument(
        "--energy",
        help='implicit: "elastic", "condensed" (von Mises), "random" (random weights, for '
        "cost) or a model file for every plastic material",
    )
    bench.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="implicit: override an [integrator] key, e.g. --set anderson_depth=5; "
        "--set mu_s=F sets mu_s = F times each plastic material's shear modulus",
    )
    bench.add_argument(
        "--reference",
        metavar="PYTHON",
        help="also time the Taichi reference (bench/taichi_reference.py) with this interpreter "
        "side by side with pnetsim on one thread (make bench sets it up)",
    )

    cmp_ = sub.add_parser("compare", allow_abbrev=False, help="grid-mass IoU of two runs")
    cmp_.add_argument("a", type=Path)
    cmp_.add_argument("b", type=Path)
    cmp_.add_argument("--plot", type=Path, help="PNG to write (default: B/compare.png)")

    render = sub.add_parser("render", allow_abbrev=False, help="PNG frames of a run")
    render.add_argument("run", type=Path)
    render.add_argument("--field", default="speed")
    render.add_argument(
        "--frames", default="all", help="all, last, or frame numbers like 0,10,last (-1 = last)"
    )
    render.add_argument("--out", type=Path, help="directory (default: RUN/render)")
    return parser


def _split_petsc(args: list[str]) -> tuple[list[str], list[str]]:
    """Separate PETSc options (``-name [value]``) from pnetsim's own arguments."""
    parser = _parser()
    ours, rest = parser.parse_known_args(args)
    petsc: list[str] = []
    for tok in rest:
        if (
            tok.startswith("-")
            and not tok.startswith("--")
            and len(tok) > 1
            and not _is_number(tok)
        ):
            petsc.append(tok)
        elif petsc and not tok.startswith("--"):
            petsc.append(tok)  # the value of the preceding PETSc option
        else:
            parser.error(f"unrecognized argument: {tok}")
    return ours, petsc


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _init_petsc(petsc_args: list[str]) -> None:
    import petsc4py

    petsc4py.init([sys.argv[0], *petsc_args])
    from petsc4py import PETSc

    opts = PETSc.Options()
    if petsc_args and not opts.hasName("options_left"):
        opts.setValue("options_left", "true")  # report unused (mistyped) options at exit


def _cmd_run(args: argparse.Namespace) -> int:
    from mpi4py import MPI

    from pnetsim.config import load_scene
    from pnetsim.io.rundir import PARTICLES_FILE, XDMF_FILE, check_run_dir
    from pnetsim.simulation import Simulation

    comm = MPI.COMM_WORLD
    scene = load_scene(args.scene, integrator=args.integrator, dt=args.dt, end_time=args.end_time)
    if args.steps is not None and args.steps < 1:
        _fail("--steps: must be ≥ 1")
    restart = args.restart is not None
    out = args.restart if restart else (args.out or Path("out") / args.scene.stem)
    if restart and args.out is not None and args.out != args.restart:
        _fail("--out and --restart name different directories; a restart writes into its own run")
    if not restart:
        check_run_dir(out, comm, force=args.force)  # refuse early; Simulation prepares it
    progress = "none" if args.quiet else args.progress
    sim = Simulation(scene, out, comm, restart=restart, progress=progress, force=args.force)
    try:
        sim.run(max_steps=args.steps)
    except BaseException:
        # PETSc objects a failed solve left half set up may refuse to be destroyed; that
        # must not replace the run's own message (its frames are on disk already)
        with contextlib.suppress(Exception):
            sim.close()
        raise
    sim.close()
    if comm.rank == 0 and not args.quiet:
        print(f"wrote {out / PARTICLES_FILE} and {out / XDMF_FILE} (open it in ParaView)")
    return 0


def _cmd_bench(args: argparse.Namespace, petsc_args: list[str]) -> int:
    if args.what == "implicit":
        from pnetsim.bench_implicit import (
            DEFAULT_CASES,
            ENERGY_KEYWORDS,
            SCENES,
            check_sets,
            run_implicit_benchmark,
        )

        cases = tuple(args.cases.split(",")) if args.cases else DEFAULT_CASES
        unknown = sorted(set(cases) - set(SCENES))
        if unknown:
            _fail(f"--cases: unknown {', '.join(unknown)}; choose from {', '.join(SCENES)}")
        try:
            ranks = tuple(int(n) for n in args.ranks.split(","))
        except ValueError:
            _fail(f"--ranks: expected rank counts separated by commas, got {args.ranks!r}")
        for name, values in (("repeat", [args.repeat]), ("ranks", ranks), ("steps", [args.steps])):
            for value in values:  # --steps may be left out (None)
                if value is not None and value < 1:
                    _fail(f"--{name}: expected a positive count, got {value}")
        energy = args.energy
        if energy is not None and energy not in ENERGY_KEYWORDS:
            if not Path(energy).is_file():
                _fail(
                    f"--energy: no model file {energy}; give one, or {', '.join(ENERGY_KEYWORDS)}"
                )
            energy = str(Path(energy).resolve())  # the workers may run elsewhere
        try:
            check_sets(args.set)
        except ValueError as exc:
            _fail(str(exc))
        run_implicit_benchmark(cases, ranks, args.steps, energy, petsc_args, args.set, args.repeat)
        return 0
    if petsc_args:
        _fail(f"bench explicit takes no PETSc options: {' '.join(petsc_args)}")
    from pnetsim.bench import CASES, run_explicit_benchmark

    cases = tuple(args.cases.split(",")) if args.cases else CASES
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        _fail(f"--cases: unknown {', '.join(unknown)}; choose from {', '.join(CASES)}")
    run_explicit_benchmark(quick=args.quick, cases=cases)
    if args.reference:
        from pnetsim.bench import run_reference_comparison

        run_reference_comparison(args.reference, quick=args.quick)
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from pnetsim.analysis.compare import compare_runs

    result = compare_runs(args.a, args.b)
    print(result.table())
    plot = result.plot(args.plot or args.b / "compare.png")  # in pnetsim.io.rundir.RUN_FILES
    print(f"plot: {plot}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from pnetsim.analysis.render import render_run

    frames = args.frames
    if frames not in ("all", "last"):
        try:  # frame numbers; negative ones and "last" count from the end
            frames = [-1 if f == "last" else int(f) for f in frames.split(",")]
        except ValueError:
            _fail(
                f"--frames: expected all, last or frame numbers like 0,10,last; got {args.frames!r}"
            )
    paths = render_run(args.run, args.out, field=args.field, frames=frames)
    print(f"wrote {len(paths)} PNG file(s) to {paths[0].parent if paths else args.out}")
    return 0


def _fail(message: str) -> None:
    raise _UsageError(message)


class _UsageError(Exception):
    pass


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, petsc_args = _split_petsc(argv)
    if args.command == "run":
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        _init_petsc(petsc_args)
    elif petsc_args and args.command != "bench":
        _parser().error(f"{args.command} takes no PETSc options: {' '.join(petsc_args)}")
    from pnetsim.errors import ERROR_PREFIX, PnetsimError

    commands = {
        "run": _cmd_run,
        "bench": lambda a: _cmd_bench(a, petsc_args),
        "compare": _cmd_compare,
        "render": _cmd_render,
    }
    try:
        return commands[args.command](args)
    except (PnetsimError, _UsageError) as exc:
        # Raised on every rank alike (validation and collective checks): exit cleanly.
        if _rank() == 0:
            print(f"{ERROR_PREFIX}{exc}", file=sys.stderr)
        return 2
    except Exception:
        # A bug on one rank would leave the others blocked in a collective: abort the job.
        if "mpi4py.MPI" in sys.modules and sys.modules["mpi4py.MPI"].COMM_WORLD.size > 1:
            import traceback

            traceback.print_exc()
            sys.stderr.flush()
            sys.modules["mpi4py.MPI"].COMM_WORLD.Abort(1)
        raise


def _rank() -> int:
    if "mpi4py.MPI" in sys.modules:
        return sys.modules["mpi4py.MPI"].COMM_WORLD.rank
    return 0


if __name__ == "__main__":
    sys.exit(main())
