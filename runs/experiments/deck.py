#!/usr/bin/env python
"""The deck's experiments (docs/method.md §7) against the explicit ground truth, 2D and 3D.

    .venv/bin/python runs/experiments/deck.py --scene sand2d
    .venv/bin/python runs/experiments/deck.py --scene sand2d,snow2d,metal2d --jobs 2 \\
        --figures runs/experiments
    .venv/bin/python runs/experiments/deck.py --scene sand2d --end-time 1.0 --fine-end-time 0.01
    .venv/bin/python runs/experiments/deck.py --scene sand3d,snow3d,metal3d --energies elastic \\
        --ranks 2 --figures runs/experiments
    .venv/bin/python runs/experiments/deck.py --scene sand3d --dt 4e-3 --ranks 2

For each scene of ``DECK`` it runs, each as its own process (``--ranks`` MPI ranks,
``--jobs`` at a time):

* the ground truth, explicit at ``truth_dt`` (1e-5), over the window ``[0, end]`` and, with
  denser frames, over the short window ``[0, fine_end]``;
* the explicit integrator at its largest stable Δt (the scene's CFL limit) over ``[0, end]``;
* the implicit integrator with each energy (``trained``: the shipped PlasticityNet model of
  the entry, ``elastic``: ``energy = "elastic"``, NN = ψ) at ``fine_dt`` (1e-5) over
  ``[0, fine_end]`` and at the deck's large Δt over ``[0, end]``.

It prints, and writes to ``OUT/SCENE/summary.{json,md}``, one row per run: the grid-mass IoU
over time against the ground truth of the same window (``pnetsim.analysis.compare``: mean,
minimum, final), the wall seconds per frame (wall time of the time loop without output,
per simulated second, times the scene's frame interval), the ratio of that to the explicit
integrator's at Δt = 1e-5 and at its CFL limit (> 1: faster than it), the F₀ fixed-point,
Newton and KSP iterations per step and the median F₀ contraction factor (velocity change of
one F₀ iteration over the previous one's). It writes one IoU-over-time plot per scene
(``SCENE_iou.png``) and the runs' frames side by side (``SCENE_frames.png``: the large-Δt
window; ``SCENE_frames_fine.png``: the short window), coloured by speed.

The 3D entries (``sand3d``, ``snow3d``, ``metal3d``) take the explicit run at its CFL limit
as the reference (a Δt = 1e-5 ground truth would take hours here) and have no short window;
their frames are drawn from the side (x against z) and each run's last frame is also rendered
in 3D as ``pnetsim render`` draws it (``SCENE_RUN.png``). ``--energies`` also accepts
``condensed`` (von Mises's exact one-step potential), run where every plastic material of the
scene is von Mises.

Our 2-core machine forces short windows (the defaults in ``DECK``); ``--end-time`` and
``--fine-end-time`` set them for a bigger machine (the scene files' ``[time] end`` is the full
deck). ``--dt`` replaces the deck's large Δt of the implicit runs (e.g. a 3D scene at a larger
multiple of its coarse grid's explicit limit). A scene is added by a ``DECK`` entry;
``metal2d_stiff`` (E = 1e10, where no explicit ground truth at 1e-5 exists: ``truth_dt=None``
makes the explicit run at its CFL limit the reference, 235 000 steps over its 0.1 s window) is
one.

``--reuse`` keeps runs whose recorded specification is unchanged (re-measure, re-plot). A
ratio of two runs' timings is marked ``†`` where they come from different invocations: a kept
run was timed on another day, under another load, perhaps with other code ("code:" lists each
run's commit). Move the runs away to time them side by side.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import re
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Entry:
    """One scene of the deck.

    ``models``: plastic material name → shipped model (relative to the repository root) for the
    ``trained`` energy. ``end``/``interval``: the large-Δt window and its frame spacing;
    ``fine_end``/``fine_interval``: the short window of the Δt = ``fine_dt`` implicit runs.
    ``truth_dt``: the explicit ground truth's Δt (None: the explicit CFL limit).
    ``fine_dt``: None skips the short window (the 3D scenes, where 1e-5 s steps cost too much
    here).
    """

    scene: str
    models: dict[str, str]
    large_dt: float = 1e-3
    fine_dt: float | None = 1e-5
    truth_dt: float | None = 1e-5
    end: float = 0.1
    fine_end: float = 1e-3
    interval: float = 0.01
    fine_interval: float = 1e-4


#: The deck's 2D and 3D scenes with windows that fit a shared 2-core machine (module doc).
DECK: dict[str, Entry] = {
    "sand2d": Entry(
        "runs/sand2d.toml",
        {"sand": "models/sand2d.pt"},
        end=0.3,
        interval=0.02,
        fine_end=1e-3,
        fine_interval=1e-4,
    ),
    "snow2d": Entry(
        "runs/snow2d.toml",
        {"snow": "models/snow2d.pt"},
        end=0.1,
        interval=0.01,
        fine_end=1e-3,
        fine_interval=1e-4,
    ),
    "metal2d": Entry(
        "runs/metal2d.toml",
        {"metal": "models/metal2d_e7.pt"},
        end=0.02,
        interval=0.002,
        fine_end=5e-4,
        fine_interval=5e-5,
    ),
    # E = 1e10: no Δt = 1e-5 ground truth (the explicit limit is 4.3e-7 s), so the explicit run
    # at that limit is the reference (235 000 steps over 0.1 s); the short window at Δt = 1e-3.
    "metal2d_stiff": Entry(
        "runs/metal2d_stiff.toml",
        {"metal": "models/metal2d.pt"},
        large_dt=1e-2,
        fine_dt=1e-3,
        truth_dt=None,
        end=0.1,
        interval=0.01,
        fine_end=0.01,
        fine_interval=0.001,
    ),
    # 3D: the explicit run at its CFL limit is the reference (a 1e-5 s ground truth would take
    # hours here), no short window; frames also rendered in 3D (SCENE_RUN.png).
    "sand3d": Entry(
        "runs/sand3d.toml",
        {"sand": "models/sand3d.pt"},
        truth_dt=None,
        fine_dt=None,
        end=0.3,
        interval=0.02,
    ),
    "snow3d": Entry(
        "runs/snow3d.toml",
        {"snow": "models/snow3d.pt"},
        truth_dt=None,
        fine_dt=None,
        end=0.1,
        interval=0.01,
    ),
    "metal3d": Entry(
        "runs/metal3d.toml",
        {"metal": "models/metal3d.pt"},
        truth_dt=None,
        fine_dt=None,
        end=0.05,
        interval=0.005,
    ),
}
#: ``condensed`` (von Mises only: its exact one-step potential, no F₀ loop) runs only where
#: every plastic material of the entry is von Mises; it is not in the default selection.
ENERGIES = ("trained", "elastic", "condensed")
DEFAULT_ENERGIES = ("trained", "elastic")


def _rel(path: Path) -> str:
    """``path`` relative to the repository root when inside it (printed output stays portable)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


# ----------------------------------------------------------------------------- scene files
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if isinstance(v, int) or math.isfinite(v) else str(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    """TOML text for a scene-like dict (tables, arrays of tables, scalars, lists of scalars);
    ``tomllib.loads(to_toml(d)) == d``."""

    def is_table_list(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(e, dict) for e in v)

    lines = [
        f"{k} = {_toml_value(v)}"
        for k, v in data.items()
        if not isinstance(v, dict) and not is_table_list(v)
    ]
    for k, v in data.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            body = to_toml(v, name)
            lines += ["", f"[{name}]", body] if body else ["", f"[{name}]"]
        elif is_table_list(v):
            for e in v:
                lines += ["", f"[[{name}]]", to_toml(e, name)]
    return "\n".join(line for line in lines if line is not None).strip("\n")


def case_scene(
    base: dict[str, Any],
    *,
    integrator: str,
    dt: float,
    end: float,
    interval: float,
    energy: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The scene ``base`` (parsed TOML) as one run of the deck: integrator, Δt, end time,
    frame interval, no intermediate checkpoints and, for the implicit runs, each plastic
    material's ``energy`` (``"elastic"`` or a model path)."""
    data = copy.deepcopy(base)
    data.setdefault("integrator", {}).update(type=integrator, dt=float(dt))
    data.setdefault("time", {})["end"] = float(end)
    data.setdefault("output", {}).update(interval=float(interval), checkpoint_every=10**6)
    for name, value in (energy or {}).items():
        data["materials"][name]["energy"] = value
    return data


# ----------------------------------------------------------------------------- the runs
def plan(name: str, entry: Entry, energies: tuple[str, ...], stable_dt: float) -> list[dict]:
    """The runs of one scene: ``{"run", "kind", "window", "integrator", "dt", "end",
    "interval", "energy"}`` each; ``kind`` is ``truth``, ``explicit_cfl`` or an energy name."""
    truth_dt = entry.truth_dt if entry.truth_dt is not None else stable_dt
    windows = {"large": (entry.end, entry.interval), "fine": (entry.fine_end, entry.fine_interval)}
    runs = []

    def add(run, kind, window, integrator, dt, energy=None):
        end, interval = windows[window]
        runs.append(
            {
                "scene": name,
                "run": run,
                "kind": kind,
                "window": window,
                "integrator": integrator,
                "dt": float(dt),
                "end": float(end),
                "interval": float(interval),
                "energy": energy,
            }
        )

    fine = entry.fine_dt is not None
    add(f"explicit_{truth_dt:.0e}", "truth", "large", "explicit", truth_dt)
    if fine:
        add(f"explicit_{truth_dt:.0e}_fine", "truth", "fine", "explicit", truth_dt)
    if entry.truth_dt is not None:
        add("explicit_cfl", "explicit_cfl", "large", "explicit", stable_dt)
    plastic = list(entry.models)
    materials = tomllib.loads((ROOT / entry.scene).read_text())["materials"]
    von_mises = all(materials[m].get("plasticity") == "von_mises" for m in plastic)
    for e in energies:
        if e == "condensed" and not von_mises:
            continue
        model = {m: str(ROOT / p) for m, p in entry.models.items()} if e == "trained" else None
        energy = model or dict.fromkeys(plastic, e)
        if fine:
            add(f"implicit_{e}_{entry.fine_dt:.0e}", e, "fine", "implicit", entry.fine_dt, energy)
        add(f"implicit_{e}_{entry.large_dt:.0e}", e, "large", "implicit", entry.large_dt, energy)
    return runs


def code_version() -> str:
    """The commit the run used, and the files under pnetsim/ that differed from it."""

    def git(*a):
        res = subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, check=False)
        return res.stdout.rstrip() if res.returncode == 0 else ""  # porcelain lines: " M path"

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--", "pnetsim").splitlines()
    changed = [line[3:] for line in dirty if not line[3:].endswith((".nbi", ".nbc", ".pyc"))]
    return commit + (f" + uncommitted {', '.join(changed)}" if changed else "")


#: This deck invocation: every run it makes records it, so that a ratio of two runs' timings
#: can say whether they were made side by side or one was kept by ``--reuse``.
INVOCATION = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"


def run_case(
    spec: dict, out_dir: Path, base: dict, base_dir: Path, invocation: str = INVOCATION
) -> dict:
    """Run one case in this process (collective on ``COMM_WORLD``); returns its record."""
    from mpi4py import MPI
    from petsc4py import PETSc

    from pnetsim import log
    from pnetsim.config import scene_from_dict
    from pnetsim.errors import SimulationError
    from pnetsim.simulation import Simulation

    data = case_scene(
        base,
        integrator=spec["integrator"],
        dt=spec["dt"],
        end=spec["end"],
        interval=spec["interval"],
        energy=spec["energy"],
    )
    text = to_toml(data)
    scene = scene_from_dict(data, source=text, base_dir=base_dir)
    comm = MPI.COMM_WORLD
    code = code_version()  # now: the modules were imported from this tree at start-up
    sim = Simulation(scene, out_dir, comm, progress="log", force=True)
    failure = None
    output0 = log.WALL[log.OUTPUT]
    comm.Barrier()
    t0 = time.perf_counter()
    try:
        sim.run()
    except (SimulationError, PETSc.Error) as exc:  # a result, not a crash: keep its frames
        lines = str(exc).strip().splitlines()
        failure = f"{type(exc).__name__}: " + " ".join(lines[-2:] if len(lines) > 2 else lines)
        failure += f" (at t = {sim.time:.4g} s, step {sim.step + 1})"
    wall = time.perf_counter() - t0 - (log.WALL[log.OUTPUT] - output0)
    wall = comm.allreduce(wall, op=MPI.MAX)
    integ = sim.integrator
    stats = dict(getattr(integ, "stats", {}))
    contraction = list(getattr(integ, "contraction", []))
    record = {
        "spec": spec,
        "ranks": comm.size,
        "particles": sim.n_total,
        "steps": sim.step,
        "sim_time": sim.time,
        "wall_s": wall,
        "stats": stats,
        "contraction": contraction,
        "failure": failure,
        "code": code,
        "invocation": invocation,
    }
    try:
        sim.close()
    except PETSc.Error:  # after a PETSc error inside the solver; the frames are written
        if failure is None:
            raise
    return record


def _worker(spec_path: Path) -> None:
    from mpi4py import MPI

    job = json.loads(spec_path.read_text())
    scene_path = ROOT / job["scene_file"]
    base = tomllib.loads(scene_path.read_text())
    record = run_case(job["spec"], Path(job["out"]), base, scene_path.parent, job["invocation"])
    if MPI.COMM_WORLD.rank == 0:
        Path(job["result"]).write_text(json.dumps(record))


def _launch(job: dict, ranks: int, log_path: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")  # fmt: skip
    spec_path = log_path.with_suffix(".job.json")
    spec_path.write_text(json.dumps(job))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(spec_path)]
    if ranks > 1:
        cmd = ["mpiexec", "--oversubscribe", "-n", str(ranks), *cmd]
    with open(log_path, "w") as log_file:
        res = subprocess.run(cmd, env=env, stdout=log_file, stderr=subprocess.STDOUT, check=False)
    if res.returncode != 0:
        tail = log_path.read_text()[-2000:]
        raise RuntimeError(f"run failed ({' '.join(cmd)}), log {_rel(log_path)}:\n{tail}")


_FRAME_LINE = re.compile(
    r"frame\s+\d+\s+t = (?P<t>\S+) s\s+step (?P<step>\d+).*?per step: fixed-point "
    r"(?P<fp>[\d.]+)(?: \(max \d+\))?, newton (?P<nt>[\d.]+), ksp (?P<ksp>\d+)"
    r"(?:, cutbacks (?P<cut>\d+))?"
)


def recover_crashed(spec: dict, run_dir: Path, log_path: Path) -> dict | None:
    """The record of a run whose process died (no result file) but that wrote frames: steps
    and time of its last frame, F₀/Newton/KSP iterations from its per-frame progress lines (the
    means of each frame interval, weighted by its steps), no wall time; None if it wrote no
    frame or its log has no traceback."""
    if not log_path.exists() or not (run_dir / "particles.h5").exists():
        return None
    job_path = log_path.with_suffix(".job.json")
    if job_path.exists() and json.loads(job_path.read_text())["spec"] != spec:
        return None
    text = log_path.read_text()
    if "Traceback" not in text:
        return None
    from pnetsim.analysis.runfile import Run

    run = Run.open(run_dir)
    if not run.frames:
        return None
    stats = {"steps": 0, "fixed_point": 0.0, "newton": 0.0, "ksp": 0.0, "cutbacks": 0}
    last = 0
    for m in _FRAME_LINE.finditer(text):
        step = int(m["step"])
        n, last = step - last, step
        if n <= 0:
            continue
        stats["steps"] += n
        for key, group in (("fixed_point", "fp"), ("newton", "nt"), ("ksp", "ksp")):
            stats[key] += float(m[group]) * n
        stats["cutbacks"] += int(m["cut"] or 0)
    error = [line for line in text.strip().splitlines() if line.strip()][-1].strip()
    _, t_last, step_last = run.frames[-1]
    return {
        "spec": spec,
        "ranks": None,
        "particles": None,
        "steps": int(step_last),
        "sim_time": float(t_last),
        "wall_s": math.nan,
        "stats": stats if stats["steps"] else {},
        "contraction": [],
        "failure": f"process died after its last frame (t = {t_last:.4g} s): {error}",
        "code": "not recorded",
        "invocation": INVOCATION,
    }


# ----------------------------------------------------------------------------- bookkeeping
def measure(records: dict[str, dict], out: Path, frame: float) -> list[dict]:
    """One row per run: IoU against the ground truth of its window, timing and iterations."""
    from pnetsim.analysis.compare import compare_runs

    truth = {
        r["spec"]["window"]: name for name, r in records.items() if r["spec"]["kind"] == "truth"
    }
    large_truth = records[truth["large"]]

    def rate(r):  # wall seconds per simulated second
        return r["wall_s"] / r["sim_time"] if r["sim_time"] > 0 else math.nan

    cfl = next((r for r in records.values() if r["spec"]["kind"] == "explicit_cfl"), None)
    fine_truth = math.isclose(large_truth["spec"]["dt"], 1e-5)  # what "vs expl 1e-5" means
    if cfl is None and not fine_truth:  # the 3D entries: the truth runs at the CFL limit
        cfl = large_truth
    rows = []
    for name, r in records.items():
        spec, s = r["spec"], r["stats"]
        row = {
            "run": name,
            "kind": spec["kind"],
            "window": spec["window"],
            "dt": spec["dt"],
            "steps": r["steps"],
            "t_end": r["sim_time"],
            "wall_s": r["wall_s"],
            "s_per_frame": rate(r) * frame,
            "vs_explicit": rate(large_truth) / rate(r) if fine_truth else math.nan,
            "vs_explicit_cfl": rate(cfl) / rate(r) if cfl else math.nan,
            "vs_explicit_side_by_side": _side_by_side(large_truth, r),
            "vs_explicit_cfl_side_by_side": cfl is not None and _side_by_side(cfl, r),
            "failure": r["failure"],
        }
        steps = max(s.get("steps", 0), 1)
        for k in ("fixed_point", "newton", "ksp"):
            row[f"{k}_per_step"] = s[k] / steps if k in s else math.nan
        row["cutbacks"] = s.get("cutbacks", 0)
        c = r["contraction"]
        row["contraction"] = float(np.median(c)) if c else math.nan
        if spec["kind"] == "truth":
            row.update(iou_mean=1.0, iou_min=1.0, iou_final=1.0, times=[], iou=[])
        else:
            cmp_ = compare_runs(out / truth[spec["window"]], out / name)
            row.update(
                iou_mean=float(np.mean(cmp_.iou)),
                iou_min=float(np.min(cmp_.iou)),
                iou_final=float(cmp_.iou[-1]),
                times=cmp_.times.tolist(),
                iou=cmp_.iou.tolist(),
            )
        rows.append(row)
    return rows


def _side_by_side(a: dict, b: dict) -> bool:
    """Whether two runs were made by the same invocation (a record from before invocations
    were recorded is from another, except against itself)."""
    if a is b:
        return True
    return a.get("invocation") is not None and a.get("invocation") == b.get("invocation")


#: Marks a ratio to a run that ``--reuse`` kept from another invocation.
KEPT = "†"


def _f(v: float, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def table(rows: list[dict]) -> str:
    """The rows as a markdown table (also what is printed)."""
    head = ("run", "Δt", "steps", "t_end", "wall s", "s/frame", "vs expl 1e-5", "vs expl CFL",
            "IoU mean", "IoU min", "IoU final", "F0/step", "newton/step", "ksp/step", "contr",
            "cut")  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["run"] + (" (failed)" if r["failure"] else ""),
            f"{r['dt']:.3g}",
            str(r["steps"]),
            f"{r['t_end']:.4g}",
            _f(r["wall_s"], ".1f"),
            _f(r["s_per_frame"], ".3g"),
            _ratio(r, "vs_explicit"),
            _ratio(r, "vs_explicit_cfl"),
            _f(r["iou_mean"], ".3f"),
            _f(r["iou_min"], ".3f"),
            _f(r["iou_final"], ".3f"),
            _f(r["fixed_point_per_step"], ".1f"),
            _f(r["newton_per_step"], ".1f"),
            _f(r["ksp_per_step"], ".0f"),
            _f(r["contraction"], ".2f"),
            str(r["cutbacks"]) if r["kind"] not in ("truth", "explicit_cfl") else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if any(KEPT in line for line in lines[2:]):
        lines.append(
            f"\n{KEPT} against a run that --reuse kept from another invocation: not timed side "
            "by side (the machine, its load and the code may differ)"
        )
    return "\n".join(lines)


def _ratio(row: dict, key: str) -> str:
    cell = _f(row[key], ".3g")
    return cell + KEPT if cell != "-" and not row[f"{key}_side_by_side"] else cell


# ----------------------------------------------------------------------------- figures
def plot_iou(name: str, rows: list[dict], path: Path) -> Path:
    """IoU over time against the ground truth: the large-Δt window and the short window."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    windows = [w for w in ("large", "fine") if any(r["window"] == w for r in rows)]
    fig = Figure(figsize=(5.0 * len(windows), 3.6), dpi=90, layout="constrained")
    FigureCanvasAgg(fig)
    axes = dict(zip(windows, fig.subplots(1, len(windows), squeeze=False)[0], strict=True))
    for r in rows:
        if r["kind"] == "truth" or not r["times"]:
            continue
        axes[r["window"]].plot(r["times"], r["iou"], "o-", ms=3, label=r["run"])
    for window, ax in axes.items():
        ax.axhline(0.95 if window == "fine" else 0.85, color="grey", ls=":", lw=1)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("grid-mass IoU vs ground truth")
        ax.set_title(f"{name}: {'short window, Δt = 1e-5' if window == 'fine' else 'large Δt'}")
        ax.set_ylim(max(0.0, min([0.8, *[min(r["iou"]) - 0.02 for r in rows if r["iou"]]])), 1.01)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.savefig(path)
    return path


def plot_frames(
    name: str,
    runs: list[tuple[str, Path]],
    times: list[float],
    path: Path,
    title: str,
    tol: float = 0.0,
) -> Path:
    """Particles of each run (columns) at each time (rows), coloured by speed, one scale; each
    run's frame nearest to the time, if within ``tol`` (its time is in the panel's title).
    3D runs are seen from the side: x against the last (vertical) axis."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from pnetsim.analysis.runfile import Run

    opened = [(label, Run.open(p)) for label, p in runs]
    panels: list[list[tuple[str, dict | None]]] = []
    for t in times:
        row = []
        for label, run in opened:
            k = int(np.argmin(np.abs(run.times - t))) if run.frames else -1
            if k < 0 or abs(run.times[k] - t) > tol + 1e-9 * max(1.0, t):
                row.append((label, None))
            else:
                row.append((label, run.frame(run.frames[k][0], fields=("x", "v"))))
        panels.append(row)
    frames = [f for row in panels for _, f in row if f is not None]
    for f in frames:  # (horizontal, vertical) coordinates; 3D: a side view
        f["x"] = f["x"][:, [0, f["x"].shape[1] - 1]]
    xs = np.concatenate([f["x"] for f in frames])
    speeds = np.concatenate([np.linalg.norm(f["v"], axis=1) for f in frames])
    lo, hi = xs.min(axis=0), xs.max(axis=0)
    pad = 0.05 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    lo[1] = max(lo[1], 0.0)
    vmax = float(np.percentile(speeds, 99.5)) or 1.0
    aspect = (hi[1] - lo[1]) / (hi[0] - lo[0])
    ncol, nrow = len(opened), len(times)
    width = 3.2 * ncol
    fig = Figure(
        figsize=(width + 0.8, 3.2 * aspect * nrow + 0.5 * nrow + 0.4), dpi=80, layout="constrained"
    )
    FigureCanvasAgg(fig)
    grid = fig.subplots(nrow, ncol, squeeze=False)
    ppu = 3.2 * 80 / (hi[0] - lo[0])  # pixels per metre
    dx = opened[0][1].dx
    size = (max(1.0, 0.7 * dx * ppu) * 72 / 80) ** 2
    sc = None
    for i, row in enumerate(panels):
        for j, (label, f) in enumerate(row):
            ax = grid[i][j]
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
            if f is None:
                ax.text(0.5, 0.5, "no frame", ha="center", va="center", transform=ax.transAxes)
            else:
                v = np.linalg.norm(f["v"], axis=1)
                sc = ax.scatter(f["x"][:, 0], f["x"][:, 1], c=v, s=size, cmap="viridis",
                                vmin=0.0, vmax=vmax, linewidths=0, rasterized=True)  # fmt: skip
            when = times[i] if f is None else f["time"]
            ax.set_title(f"{label}\nt = {when:.4g} s", fontsize=8)
    if sc is not None:
        fig.colorbar(sc, ax=grid.ravel().tolist(), shrink=0.9, label="speed (m/s)")
    fig.suptitle(f"{name}: {title}", fontsize=10)
    fig.savefig(path)
    return path


def render_3d(name: str, runs: list[tuple[str, Path]], where: Path) -> list[str]:
    """Each 3D run's last frame as ``pnetsim render`` draws it: ``SCENE_RUN.png``."""
    from pnetsim.analysis.render import render_run

    written = []
    for label, path in runs:
        (png,) = render_run(path, path / "render", frames="last", size_px=640)
        target = where / f"{name}_{label}.png"
        target.write_bytes(png.read_bytes())
        written.append(target.name)
    return written


# ----------------------------------------------------------------------------- driver
def with_overrides(entry: Entry, args: argparse.Namespace) -> Entry:
    """``entry`` with the command line's windows (``--end-time``, ``--fine-end-time``, the
    latter only where the entry has a short window) and large Δt (``--dt``)."""
    return replace(
        entry,
        end=args.end_time or entry.end,
        large_dt=args.dt or entry.large_dt,
        fine_end=(args.fine_end_time or entry.fine_end) if entry.fine_dt else entry.fine_end,
    )


def run_scene(name: str, entry: Entry, args: argparse.Namespace) -> list[dict]:
    from pnetsim.config import load_scene

    out = args.out / name
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    scene_file = ROOT / entry.scene
    base = tomllib.loads(scene_file.read_text())
    frame = float(base.get("output", {}).get("interval", 0.01))
    stable_dt = load_scene(scene_file, integrator="explicit").stable_dt()
    entry = with_overrides(entry, args)
    specs = plan(name, entry, args.energies, stable_dt)
    # longest first, so that two jobs at a time finish together
    cost = {"explicit": 1.0, "implicit": 300.0}
    specs.sort(key=lambda s: -cost[s["integrator"]] * s["end"] / s["dt"])
    records: dict[str, dict] = {}

    def one(spec):
        result = logs / f"{spec['run']}.result.json"
        log_path = logs / f"{spec['run']}.log"
        if args.reuse and result.exists():
            old = json.loads(result.read_text())
            if old["spec"] == spec and (out / spec["run"] / "particles.h5").exists():
                return spec["run"], old
        if args.reuse and not result.exists():
            crashed = recover_crashed(spec, out / spec["run"], log_path)
            if crashed is not None:
                return spec["run"], crashed
        job = {"spec": spec, "out": str(out / spec["run"]), "result": str(result),
               "scene_file": entry.scene, "invocation": INVOCATION}  # fmt: skip
        t0 = time.perf_counter()
        try:
            _launch(job, args.ranks, log_path)
        except RuntimeError:
            record = recover_crashed(spec, out / spec["run"], log_path)
            if record is None:
                raise
            print(f"  {name}/{spec['run']}: CRASHED ({record['failure']})", flush=True)
            return spec["run"], record
        record = json.loads(result.read_text())
        print(
            f"  {name}/{spec['run']}: {record['steps']} steps to t = {record['sim_time']:.4g} s, "
            f"loop {record['wall_s']:.1f} s (process {time.perf_counter() - t0:.0f} s)"
            + (f"; FAILED: {record['failure']}" if record["failure"] else ""),
            flush=True,
        )
        return spec["run"], record

    short = f"short window [0, {entry.fine_end:g}] s" if entry.fine_dt else "no short window"
    print(
        f"{name}: {len(specs)} runs, large-Δt window [0, {entry.end:g}] s, {short}; "
        f"logs in {_rel(logs)}",
        flush=True,
    )
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for run, record in pool.map(one, specs):
            records[run] = record
    order = [s["run"] for s in plan(name, entry, args.energies, stable_dt)]
    records = {k: records[k] for k in order}
    rows = measure(records, out, frame)
    truth_large = next(r for r in rows if r["kind"] == "truth" and r["window"] == "large")
    head = (
        f"{name} ({entry.scene}; {records[truth_large['run']]['particles']} particles; "
        f"{args.ranks} rank(s) per run, {args.jobs} run(s) at a time): ground truth "
        f"{truth_large['run']}; explicit CFL limit {stable_dt:.3g} s; large-Δt window "
        f"[0, {entry.end:g}] s, "
        + (
            f"short window (Δt = {entry.fine_dt:g} implicit runs) [0, {entry.fine_end:g}] s"
            if entry.fine_dt
            else "no short window"
        )
        + f"; frame = {frame:g} s simulated; "
        f"trained = {', '.join(entry.models.values())}"
    )
    md = head + "\n\n" + table(rows) + "\n"
    versions: dict[str, list[str]] = {}
    for run, r in records.items():
        versions.setdefault(r.get("code", "not recorded"), []).append(run)
    md += "\ncode: " + "; ".join(f"{v}: {', '.join(runs)}" for v, runs in versions.items()) + "\n"
    failures = [f"- {r['run']}: {r['failure']}" for r in rows if r["failure"]]
    if failures:
        md += "\n" + "\n".join(failures) + "\n"
    print("\n" + md, flush=True)
    (out / "summary.md").write_text(md)
    (out / "summary.json").write_text(json.dumps({"scene": name, "header": head, "rows": rows}))
    figs = [args.figures] if args.figures else []
    for where in [out, *figs]:
        where.mkdir(parents=True, exist_ok=True)
        plot_iou(name, rows, where / f"{name}_iou.png")
        large = [(r["run"], out / r["run"]) for r in rows if r["window"] == "large"]
        fine = [(r["run"], out / r["run"]) for r in rows if r["window"] == "fine"]
        h = entry.interval  # the rows: a third, two thirds and all of the window, on frames
        times = [round(f * entry.end / h) * h for f in (1 / 3, 2 / 3, 1)]
        plot_frames(name, large, times, where / f"{name}_frames.png", "large-Δt window", h / 2)
        written = [f"{name}_iou.png", f"{name}_frames.png"]
        if fine:
            plot_frames(name, fine, [entry.fine_end], where / f"{name}_frames_fine.png",
                        "short window", entry.fine_interval / 2)  # fmt: skip
            written.append(f"{name}_frames_fine.png")
        if len(base["domain"]["size"]) == 3:
            written += render_3d(name, large, where)
    where = ", ".join(_rel(w) for w in [out, *figs])
    print(f"figures: {', '.join(dict.fromkeys(written))} in {where}")
    return rows


def _args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="sand2d", help=f"comma-separated, of {', '.join(DECK)}")
    ap.add_argument("--end-time", type=float, help="large-Δt window, s (default: per scene)")
    ap.add_argument(
        "--dt", type=float, help="the implicit runs' large Δt, s (default: per scene, the deck's)"
    )
    ap.add_argument(
        "--fine-end-time", type=float, help="short window of the Δt = 1e-5 runs, s (per scene)"
    )
    ap.add_argument(
        "--energies",
        default=",".join(DEFAULT_ENERGIES),
        help="comma-separated, of trained,elastic,condensed (von Mises scenes only)",
    )
    ap.add_argument("--ranks", type=int, default=1, help="MPI ranks per run")
    ap.add_argument("--jobs", type=int, default=1, help="runs at a time")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "experiments")
    ap.add_argument("--figures", type=Path, help="also write the PNGs here")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="keep runs whose spec is unchanged (ratios to kept runs are marked †)",
    )
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.energies = tuple(e for e in args.energies.split(",") if e)
    if set(args.energies) - set(ENERGIES):
        ap.error(f"--energies: choose from {', '.join(ENERGIES)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _args(argv)
    if args.worker:
        _worker(args.worker)
        return 0
    names = [s for s in args.scene.split(",") if s]
    unknown = sorted(set(names) - set(DECK))
    if unknown:
        print(f"--scene: unknown {', '.join(unknown)}; choose from {', '.join(DECK)}")
        return 2
    t0 = time.perf_counter()
    for name in names:
        run_scene(name, DECK[name], args)
    print(f"total wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
