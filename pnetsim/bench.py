"""``pnetsim bench explicit``: particle-steps per second of the explicit step.

The parent process launches ``mpiexec -n 1`` and ``-n 2`` workers on the same scenes (a
process that has initialised MPI cannot launch mpiexec) and prints one table, so the 2-rank
speedup is measured side by side. Scenes (the foundation issue's reference configurations):

* 2D sand column: 20 800 particles (4 per cell) on a 256² grid, StVK-Hencky + Drucker-Prager.
* 3D sand column: 34 816 particles (8 per cell) on a 64³ grid, same material.
* The same columns of snow (Neo-Hookean-Borden + Cam-Clay), metal (StVK-Hencky + von Mises)
  and an elastic solid (Neo-Hookean), for the cost of each model.

Timing excludes the first steps (JIT compilation, first allocation) and all output; each
worker reports the median of three timed windows.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from pnetsim.errors import PnetsimError, worker_reason

#: The benchmark materials: the same stiffness everywhere so the time steps agree.
MATERIALS = {
    "sand": {"elasticity": "stvk_hencky", "plasticity": "drucker_prager", "E": 3.537e5,
             "nu": 0.3, "rho": 2200.0, "friction_angle": 30.0},
    "snow": {"elasticity": "neo_hookean_borden", "plasticity": "cam_clay", "E": 3.537e5,
             "nu": 0.3, "rho": 2200.0, "friction_angle": 45.0, "beta": 0.3, "xi": 3.0,
             "initial_log_jp": -0.05},
    "metal": {"elasticity": "stvk_hencky", "plasticity": "von_mises", "E": 3.537e5, "nu": 0.3,
              "rho": 2200.0, "yield_stress": 2e3},
    "elastic": {"elasticity": "neo_hookean", "E": 3.537e5, "nu": 0.3, "rho": 2200.0},
}  # fmt: skip
CASES = tuple(f"{d}d-{m}" for d in (2, 3) for m in MATERIALS)


def scene_dict(dim: int, material: dict, quick: bool = False) -> dict:
    """A column of 52×100 cells in 2D (20 800 particles at 4 per cell) or 16×16×17 cells in 3D
    (34 816 at 8 per cell), centred on the floor so that it spreads both ways."""
    n = 64 if quick else (256 if dim == 2 else 64)
    dx = 1.0 / n
    cols = (
        ((13, 25) if quick else (52, 100)) if dim == 2 else ((6, 6, 8) if quick else (16, 16, 17))
    )
    lower = [(n // 2 - c // 2) * dx for c in cols[:-1]] + [3 * dx]
    upper = [lo + c * dx for lo, c in zip(lower, cols, strict=True)]
    return {
        "title": f"bench {dim}D column",
        "domain": {"size": [1.0] * dim, "dx": dx},
        "boundary": {"default": "slip", ("y_min" if dim == 2 else "z_min"): "sticky"},
        "particles": {"per_cell": 4 if dim == 2 else 8},
        "materials": {"m": material},
        "bodies": [{"shape": "box", "material": "m", "lower": lower, "upper": upper}],
        "integrator": {"dt": 1e-4 if dim == 2 else 2e-4, "gravity": [0.0] * (dim - 1) + [-9.81]},
        "time": {"end": 1.0},
    }


def _worker(case: str, quick: bool) -> None:
    """Run under mpiexec: time the explicit step, print one JSON line on rank 0."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import petsc4py

    petsc4py.init([sys.argv[0]])
    from mpi4py import MPI

    from pnetsim.boundary import Walls
    from pnetsim.config import scene_from_dict
    from pnetsim.integrators import ExplicitIntegrator
    from pnetsim.simulation import distribute

    dim = int(case[0])
    material = MATERIALS[case.split("-", 1)[1]]
    scene = scene_from_dict(scene_dict(dim, material, quick))
    comm = MPI.COMM_WORLD
    grid, particles, n_total = distribute(scene, comm)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    models = [scene.materials[m] for m in scene.material_names]
    integ = ExplicitIntegrator(grid, particles, models, walls, scene.integrator.gravity)
    dt = scene.integrator.dt
    warmup, steps = (3, 20) if quick else (20, 300 if dim == 2 else 60)
    for _ in range(warmup):
        integ.step(dt)
    rates = []
    for _ in range(3):  # three timed windows; the median resists a busy neighbour
        comm.Barrier()
        t0 = time.perf_counter()
        for _ in range(steps):
            integ.step(dt)
        comm.Barrier()
        wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        rates.append(n_total * steps / wall)
    if comm.rank == 0:
        print(
            json.dumps(
                {
                    "case": case,
                    "ranks": comm.size,
                    "particles": n_total,
                    "grid": list(scene.domain.cells),
                    "steps": steps,
                    "rate": statistics.median(rates),
                }
            )
        )
    integ.destroy()
    grid.destroy()


def _launch(cmd: list[str]) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")  # fmt: skip
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    lines = res.stdout.strip().splitlines()
    if res.returncode != 0 or not lines:
        raise PnetsimError(f"bench: a worker failed: {worker_reason(res)}")
    return json.loads(lines[-1])


def _pnetsim_cmd(case: str, ranks: int, quick: bool) -> list[str]:
    mpiexec = shutil.which("mpiexec") or "mpiexec"
    return [mpiexec, "--oversubscribe", "-n", str(ranks), sys.executable, "-m", "pnetsim.bench",
            "--worker", case] + (["--quick"] if quick else [])  # fmt: skip


def run_reference_comparison(python: str, quick: bool = False, repeats: int = 3) -> list[dict]:
    """pnetsim on one rank against the Taichi reference (bench/taichi_reference.py, run by the
    interpreter ``python`` of its own venv) on the sand columns: runs alternate, medians kept."""
    script = Path(__file__).resolve().parents[1] / "bench" / "taichi_reference.py"
    rows = []
    for dim in (2, 3):
        ours, ref = [], []
        for _ in range(repeats):
            ref_cmd = [python, str(script), "--dim", str(dim)] + (["--quick"] if quick else [])
            ref.append(_launch(ref_cmd)["rate"])
            ours.append(_launch(_pnetsim_cmd(f"{dim}d-sand", 1, quick))["rate"])
        rows.append({"case": f"{dim}d-sand", "taichi": statistics.median(ref),
                     "pnetsim": statistics.median(ours), "runs": (ref, ours)})  # fmt: skip
    print(f"\n{'one thread':<12}{'Taichi':>14}{'pnetsim':>14}{'ratio':>8}   "
          f"(median of {repeats} alternating runs, M particle-steps/s)")  # fmt: skip
    for r in rows:
        print(f"{r['case']:<12}{r['taichi'] / 1e6:>14.3f}{r['pnetsim'] / 1e6:>14.3f}"
              f"{r['pnetsim'] / r['taichi']:>8.2f}")  # fmt: skip
    return rows


def run_explicit_benchmark(quick: bool = False, cases: tuple[str, ...] | None = None) -> list[dict]:
    """Launch the workers at 1 and 2 ranks and print the table. Returns the records."""
    cases = cases or CASES
    records = [_launch(_pnetsim_cmd(case, ranks, quick)) for case in cases for ranks in (1, 2)]
    print(f"{'scene':<12}{'particles':>10}{'grid':>12}{'1 rank':>14}{'2 ranks':>14}{'speedup':>9}")
    print(f"{'':<12}{'':>10}{'':>12}{'(M p-steps/s)':>14}{'(M p-steps/s)':>14}")
    for case in cases:
        one, two = (r for r in records if r["case"] == case)
        grid = "x".join(map(str, one["grid"]))
        print(
            f"{case:<12}{one['particles']:>10}{grid:>12}{one['rate'] / 1e6:>14.3f}"
            f"{two['rate'] / 1e6:>14.3f}{two['rate'] / one['rate']:>9.2f}"
        )
    return records


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker", required=True)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    _worker(a.worker, a.quick)
