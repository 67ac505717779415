"""The command line, run as a user would (a fresh process per command)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def pnetsim(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    # A clean MPI environment: the child is its own singleton job, not part of pytest's.
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMPI_", "PMIX_", "PRTE_"))}
    env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "pnetsim", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_run_writes_output_and_passes_petsc_options(tmp_path):
    res = pnetsim(
        "run", "runs/elastic2d.toml", "--out", str(tmp_path / "r"), "--steps", "20", "-log_view"
    )
    assert res.returncode == 0, res.stderr
    assert "pnetsim: P2G" in res.stdout and "pnetsim: migration" in res.stdout  # our log stages
    assert (tmp_path / "r" / "particles.h5").exists()
    assert "frame    0" in res.stdout and "particles.xdmf" in res.stdout


def test_existing_run_is_not_overwritten_without_force(tmp_path):
    out = str(tmp_path / "r")
    assert (
        pnetsim("run", "runs/elastic2d.toml", "--out", out, "--steps", "2", "--quiet").returncode
        == 0
    )
    before = (tmp_path / "r" / "particles.h5").stat().st_mtime_ns
    res = pnetsim("run", "runs/elastic2d.toml", "--out", out, "--steps", "2")
    assert res.returncode == 2
    assert "already holds a run; pass --restart" in res.stderr
    assert (tmp_path / "r" / "particles.h5").stat().st_mtime_ns == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--integrator", "implicit", "-pnetsim_hessian", "exact"], "-pnetsim_hessian: must be"),
        (
            ["--integrator", "implicit", "-pnetsim_condensed_tangent", "exact"],
            "-pnetsim_condensed_tangent: must be",
        ),
        (["--dt", "1"], "integrator.dt: dt = 1 s exceeds the explicit stability limit"),
        (["--end-time", "-1"], "--end-time: must be > 0"),
        (["--integrator", "implicit", "-ksp_type", "cgg"], "Unable to find requested KSP type"),
        (["--integrator", "implicit", "-pnetsim_matrix_free", "maybe"], "got 'maybe'"),
        (["--integrator", "implicit", "-snes_fd"], "-snes_fd: pnetsim sets its own Newton"),
        (["--integrator", "implicit", "-snes_mf", "-pc_type", "sor"], "-pc_type sor needs"),
    ],
)
def test_bad_runs_fail_with_one_line_and_write_nothing(tmp_path, args, message):
    res = pnetsim("run", "runs/elastic2d.toml", "--out", str(tmp_path / "r"), *args)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and message in res.stderr, res.stderr
    assert list(tmp_path.iterdir()) == []  # no output directory, no partial file


def test_a_failed_run_keeps_its_message_when_its_solver_refuses_to_be_destroyed(
    tmp_path, monkeypatch, capsys
):
    """A PETSc object a failed solve left half set up may raise when destroyed (PCJacobi on
    PETSc's finite-difference operator did): the user still reads the run's own error."""
    from petsc4py import PETSc

    from pnetsim import cli
    from pnetsim.errors import SimulationError
    from pnetsim.simulation import Simulation

    def failing_run(self, max_steps=None):
        raise SimulationError("step 1: the solve failed")

    def failing_close(self):
        raise PETSc.Error(73)

    monkeypatch.setattr(Simulation, "run", failing_run)
    monkeypatch.setattr(Simulation, "close", failing_close)
    out = tmp_path / "r"
    assert cli.main(["run", str(ROOT / "runs/elastic2d.toml"), "--out", str(out), "--quiet"]) == 2
    assert capsys.readouterr().err == "pnetsim: error: step 1: the solve failed\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--steps", "0"], "--steps: expected a positive count, got 0"),
        (["--ranks", "0"], "--ranks: expected a positive count, got 0"),
        (["--ranks", "1,0"], "--ranks: expected a positive count, got 0"),
        (["--ranks", "1,two"], "--ranks: expected rank counts separated by commas, got '1,two'"),
        (["--energy", "no_such.pt"], "--energy: no model file no_such.pt"),
        (
            ["--cases", "metal2d", "--steps", "1", "--energy", "models/sand2d.pt"],
            "the metal2d worker failed: materials.metal.energy: ",
        ),
    ],
)
def test_bad_implicit_bench_runs_fail_with_one_line(args, message):
    """Checked before any worker starts, or the worker's own error (a model for another
    material) on one line, not the launcher's traceback."""
    res = pnetsim("bench", "implicit", "--cases", "sand2d", *args)
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and message in res.stderr, res.stderr


def test_bad_scene_file_names_the_key(tmp_path):
    scene = tmp_path / "bad.toml"
    scene.write_text((ROOT / "runs/elastic2d.toml").read_text().replace("nu = 0.3", "nu = 0.7"))
    res = pnetsim("run", str(scene), "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "materials.rubber.nu" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_force_replaces_the_run_and_keeps_everything_else(tmp_path):
    out = tmp_path / "r"
    run = ("run", "runs/elastic2d.toml", "--out", str(out), "--quiet")
    assert pnetsim(*run, "--steps", "4").returncode == 0
    assert pnetsim("render", str(out), "--frames", "last").returncode == 0
    notes = os.urandom(256)
    (out / "notes.txt").write_bytes(notes)
    (out / "render" / "sketch.svg").write_text("<svg/>")
    res = pnetsim(*run, "--steps", "2", "--force")
    assert res.returncode == 0, res.stderr
    assert "2 entries pnetsim did not write (e.g. notes.txt); kept them" in res.stderr
    assert (out / "notes.txt").read_bytes() == notes  # byte for byte
    assert [p.name for p in (out / "render").iterdir()] == ["sketch.svg"]  # old PNGs gone
    import h5py

    with h5py.File(out / "particles.h5") as f:
        steps = sorted(int(f[g].attrs["step"]) for g in f if g.startswith("frame_"))
    assert steps == [0, 2]  # the new run only


def test_force_on_a_refused_run_keeps_the_old_run(tmp_path):
    out = tmp_path / "r"
    assert pnetsim("run", "runs/elastic2d.toml", "--out", str(out), "--steps", "2",
                   "--quiet").returncode == 0  # fmt: skip
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = pnetsim("run", "runs/elastic2d.toml", "--out", str(out), "--dt", "1", "--force")
    assert res.returncode == 2 and "stability limit" in res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_unused_petsc_option_is_reported(tmp_path):
    res = pnetsim(
        "run",
        "runs/elastic2d.toml",
        "--out",
        str(tmp_path / "r"),
        "--steps",
        "1",
        "--quiet",
        "-snes_rtoll",
        "1e-3",
    )
    assert res.returncode == 0
    assert "snes_rtoll" in res.stdout + res.stderr


TINY_IMPLICIT = """
title = "a stiff block, implicit: assembled, GAMG (its hierarchy here has no smoothed levels)"
[domain]
size = [1.0, 1.0]
dx = 0.03125
[boundary]
default = "slip"
[particles]
per_cell = 4
[materials.m]
elasticity = "stvk_hencky"
E = 1.0e10
nu = 0.3
rho = 1000.0
[[bodies]]
shape = "box"
material = "m"
lower = [0.4, 0.3]
upper = [0.6, 0.5]
[integrator]
type = "implicit"
dt = 1.0e-3
[time]
end = 0.002
[output]
interval = 0.001
"""


def test_pnetsims_own_solver_defaults_are_never_reported_unused(tmp_path):
    """The user's typo is reported; the GAMG smoother defaults pnetsim pushes are not, even
    where the hierarchy has no smoother to read them (E = 1e10 here)."""
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY_IMPLICIT)
    res = pnetsim(
        "run", str(scene), "--out", str(tmp_path / "r"), "--quiet", "-snes_rtoll", "1e-3"
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = res.stdout + res.stderr
    assert "snes_rtoll" in out
    assert "mg_levels" not in out and "pc_gamg_agg_nsmooths" not in out, out


def test_bench_quick_prints_a_row_per_case_with_a_speedup():
    res = pnetsim("bench", "explicit", "--quick", "--cases", "2d-sand,3d-metal")
    assert res.returncode == 0, res.stderr
    rows = [line.split() for line in res.stdout.splitlines() if line.startswith(("2d-", "3d-"))]
    assert [r[0] for r in rows] == ["2d-sand", "3d-metal"]
    assert all(float(r[3]) > 0 and float(r[4]) > 0 and float(r[5]) > 0 for r in rows)
    assert pnetsim("bench", "explicit", "--cases", "4d-sand").returncode == 2


def test_bench_implicit_repeated_prints_medians_and_the_ratio_range():
    """Two worker runs of one case: one row, its ratio's range in brackets around the median,
    then the ratio of the minimum step times."""
    res = pnetsim("bench", "implicit", "--cases", "sand2d_coarse", "--steps", "1", "--repeat", "2")
    assert res.returncode == 0, res.stderr
    assert "2 worker runs per case" in res.stdout
    (row,) = [line for line in res.stdout.splitlines() if line.startswith("sand2d_coarse ")]
    ratio = float(row.split()[9])
    bracket, _, minima = row.partition("[")[2].partition("]")
    low, high = (float(v) for v in bracket.split(","))
    assert 0 < low <= ratio <= high
    assert minima.split()[0] == "min" and float(minima.split()[1]) > 0
    res = pnetsim("bench", "implicit", "--repeat", "0")
    assert res.returncode == 2 and "--repeat" in res.stderr


def test_render_and_compare_on_a_real_run(tmp_path):
    out = tmp_path / "r"
    assert pnetsim("run", "runs/elastic2d.toml", "--out", str(out), "--end-time", "0.04",
                   "--quiet").returncode == 0  # fmt: skip
    res = pnetsim("render", str(out), "--frames", "0,last", "--field", "det_F")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (out / "render").iterdir()) == [
        "det_F_000000.png",
        "det_F_000002.png",
    ]
    res = pnetsim("compare", str(out), str(out))
    assert res.returncode == 0, res.stderr
    assert (out / "compare.png").exists() and "1.000" in res.stdout  # a run matches itself
    assert pnetsim("render", str(out), "--frames", "0,first").returncode == 2


def test_restart_from_the_command_line_continues_the_run(tmp_path):
    out = tmp_path / "r"
    assert pnetsim("run", "runs/elastic2d.toml", "--out", str(out), "--end-time", "0.04",
                   "--quiet").returncode == 0  # fmt: skip
    res = pnetsim("run", "runs/elastic2d.toml", "--restart", str(out), "--end-time", "0.08",
                  "--progress", "log")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "frame    3  t = 0.06 s  step 600" in res.stdout  # numbering and time carry on
    import h5py

    with h5py.File(out / "particles.h5") as f:
        steps = sorted(int(f[g].attrs["step"]) for g in f if g.startswith("frame_"))
    assert steps == [0, 200, 400, 600, 800]
    missing = pnetsim("run", "runs/elastic2d.toml", "--restart", str(tmp_path / "none"))
    assert missing.returncode == 2 and "cannot restart" in missing.stderr
