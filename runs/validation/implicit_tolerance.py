"""How tight must the implicit step's velocity criterion be? Implicit runs at several
``[integrator] tolerance`` values (and ``--criteria``, the ``criterion`` key) against the
explicit ground truth.

For each tolerance the scene runs implicitly at ``--dt`` up to ``--end`` (NN = ψ;
``--energy condensed``: von Mises materials minimize their condensed energy; ``--energy
scene``: the scene's own energies; ``--energy FILE.pt``: that network for every plastic
material), then ``pnetsim compare`` measures the grid-mass IoU over
time against the ground truth and the particle positions against the tightest tolerance's
run (Δx units; the tightest: the first criterion's smallest tolerance). Printed: F₀
iterations per step, cutbacks, wall seconds, IoU mean / min / final
against the ground truth, mean / max position difference to the tightest run. The ground
truth is an explicit run of the same scene at its own Δt, or in substeps at the explicit
stability limit where that Δt is above it (``--reference DIR``; made here if DIR has none).
``--set KEY=VALUE`` adds another ``[integrator]`` key to every implicit run; ``--mu-s F``
sets μ_s = F μ on every plastic material.

    .venv/bin/python runs/validation/implicit_tolerance.py --scene runs/sand2d.toml \\
        --reference out/tolerance/sand2d/explicit --end 0.3 --tolerances 1e-2,3e-3,1e-3
"""

from __future__ import annotations

import argparse
import os
import time
import tomllib
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def _run(data: dict, path: Path, out: Path) -> tuple[float, dict]:
    from mpi4py import MPI

    from pnetsim.config import scene_from_dict
    from pnetsim.simulation import Simulation

    scene = scene_from_dict(data, source=path.read_text(), base_dir=path.parent)
    sim = Simulation(scene, out, MPI.COMM_WORLD, progress="none", force=True)
    start = time.perf_counter()
    sim.run()
    wall = time.perf_counter() - start
    stats = dict(getattr(sim.integrator, "stats", {}))
    sim.close()
    return wall, stats


def _toml_value(text: str):
    """``text`` as a TOML value (``3e-3``, ``true``, ``"all"``), else as a bare string (``all``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=Path("runs/sand2d.toml"))
    ap.add_argument("--reference", type=Path, help="explicit ground-truth run directory")
    ap.add_argument("--out", type=Path, default=Path("out/tolerance"))
    ap.add_argument("--end", type=float, default=0.3, help="simulated seconds")
    ap.add_argument("--dt", type=float, default=1e-3, help="implicit time step")
    ap.add_argument("--tolerances", default="1e-2,3e-3,1e-3")
    ap.add_argument(
        "--criteria",
        default="volume",
        help='comma-separated "volume" (the integrator\'s default), "velocity"',
    )
    ap.add_argument(
        "--energy",
        default="elastic",
        help="elastic, condensed, scene, or a model file (.pt) for every plastic material",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="another [integrator] key for every implicit run (TOML value), e.g. regularize=all",
    )
    ap.add_argument(
        "--mu-s",
        type=float,
        help="μ_s of every plastic material as a factor on its shear modulus (default: the "
        "scene's, else μ)",
    )
    args = ap.parse_args()
    if args.mu_s is not None and not args.mu_s >= 0.0:
        ap.error(f"--mu-s: a factor ≥ 0, not {args.mu_s}")
    model_file = None
    if args.energy not in ("elastic", "condensed", "scene"):
        model_file = Path(args.energy).resolve()
        if model_file.suffix != ".pt" or not model_file.is_file():
            ap.error(f"--energy: elastic, condensed, scene or an existing .pt file, not "
                     f"{args.energy!r}")  # fmt: skip
    sets = {k: _toml_value(v) for k, _, v in (p.partition("=") for p in args.set)}
    import numpy as np

    from pnetsim.analysis.compare import compare_runs
    from pnetsim.constitutive.model import lame_parameters

    base = tomllib.loads(args.scene.read_text())
    base.setdefault("time", {})["end"] = args.end
    name = args.scene.stem
    ref = args.reference or args.out / name / "explicit"
    if not (ref / "particles.h5").exists():
        # at the scene's Δt, or in substeps at the explicit limit where it is above it
        explicit = {"type": "explicit", "on_cfl_violation": "substep"}
        data = {**base, "integrator": {**base["integrator"], **explicit}}
        wall, _ = _run(data, args.scene, ref)
        print(f"ground truth: explicit, dt = {data['integrator']['dt']:g} s (substeps at the "
              f"CFL limit where it is above it), {wall:.1f} s wall")  # fmt: skip
    tols = sorted((float(t) for t in args.tolerances.split(",")), reverse=True)
    runs = []
    criteria = args.criteria.split(",")
    for criterion, tol in ((c, t) for c in criteria for t in tols):
        data = dict(base)
        data["integrator"] = {**base["integrator"], "type": "implicit", "dt": args.dt,
                              "tolerance": tol, "criterion": criterion, **sets}  # fmt: skip
        if args.energy in ("elastic", "condensed"):  # condensed: von Mises materials only
            data["materials"] = {
                m: {k: v for k, v in t.items() if k not in ("energy", "mu_s")}
                for m, t in base["materials"].items()
            }
            for t in data["materials"].values():
                if args.energy == "condensed" and t.get("plasticity") == "von_mises":
                    t["energy"] = "condensed"
        elif model_file is not None:
            data["materials"] = {
                m: {**t, "energy": str(model_file)} if t.get("plasticity") else t
                for m, t in base["materials"].items()
            }
        if args.mu_s is not None:  # μ from the scene's elastic constants
            data["materials"] = {
                m: {**t, "mu_s": args.mu_s * lame_parameters(t["E"], t["nu"])[0]}
                if t.get("plasticity")
                else t
                for m, t in data.get("materials", base["materials"]).items()
            }
        suffix = "".join(f"_{k}-{v}" for k, v in sets.items())
        suffix += f"_mu_s-{args.mu_s:g}" if args.mu_s is not None else ""
        out = args.out / name / f"implicit_{criterion}_{tol:g}{suffix}"
        wall, stats = _run(data, args.scene, out)
        runs.append((criterion, tol, out, wall, stats))
    dx = base["domain"]["dx"]
    tight = runs[len(tols) - 1]
    print(
        f"{name}: implicit dt = {args.dt:g} s to t = {args.end:g} s, energy {args.energy}"
        f"{''.join(f', {k} = {v!r}' for k, v in sets.items())}"
        f"{f', mu_s = {args.mu_s:g} mu' if args.mu_s is not None else ''}; "
        f"IoU against {ref}; positions against {tight[0]} tolerance {tight[1]:g}"
    )
    print(f"{'criterion':>10}{'tolerance':>10}{'F0/step':>9}{'cut':>5}{'wall s':>9}"
          f"{'IoU mean':>10}{'IoU min':>9}{'IoU final':>10}{'dx mean':>9}"
          f"{'dx max':>8}")  # fmt: skip
    for criterion, tol, out, wall, stats in runs:
        c = compare_runs(ref, out)
        p = compare_runs(tight[2], out).position_error
        steps = max(stats.get("steps", 0), 1)
        print(
            f"{criterion:>10}{tol:>10g}{stats.get('fixed_point', 0) / steps:>9.1f}"
            f"{stats.get('cutbacks', 0):>5d}{wall:>9.1f}"
            f"{c.iou.mean():>10.3f}{c.iou.min():>9.3f}{c.iou[-1]:>10.3f}"
            f"{np.nanmean(p[:, 0]) / dx:>9.3f}{np.nanmax(p[:, 1]) / dx:>8.2f}"
        )


if __name__ == "__main__":
    main()
