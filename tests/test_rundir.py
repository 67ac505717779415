"""Output directories: --force removes only pnetsim's files; a refused run leaves nothing."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_all_ranks, scene_dict
from mpi4py import MPI

import pnetsim.simulation
from pnetsim.config import scene_from_dict
from pnetsim.errors import SceneError, SimulationError
from pnetsim.io import list_frames
from pnetsim.io.checkpoint import temp_path
from pnetsim.io.rundir import _scan, check_run_dir, is_run_file, prepare_run_dir
from pnetsim.simulation import Simulation

SELF = MPI.COMM_SELF


def run(data: dict, out: Path, comm: MPI.Comm, force: bool = False) -> None:
    sim = Simulation(scene_from_dict(data), out, comm, progress="none", force=force)
    try:
        sim.run()
    finally:
        sim.close()


def _scene(end: float = 0.002) -> dict:
    return scene_dict(2, time={"end": end}, output={"interval": 0.001})


_SPECK = {"shape": "box", "material": "soft", "lower": [0.5, 0.5], "upper": [0.501, 0.501]}


def _too_big_dt() -> dict:
    return scene_dict(2, integrator={"dt": 1.0})


def _foreign(out: Path) -> dict[str, bytes]:
    """Write files pnetsim does not know into ``out``; return their contents by name."""
    files = {
        "notes.txt": b"my thesis\n",
        "particles.h5.bak": os.urandom(64),
        "mine/data.bin": os.urandom(32),
        "render/keep.txt": b"keep\n",
    }
    for name, data in files.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    return files


def _unchanged(out: Path, files: dict[str, bytes]) -> bool:
    return all((out / n).is_file() and (out / n).read_bytes() == d for n, d in files.items())


def _steps(out: Path) -> list[int]:
    return [s for _, _, s in list_frames(out / "particles.h5")]


def test_every_file_a_run_and_its_tools_write_is_listed(tmp_path):
    from pnetsim.analysis import compare_runs, render_run

    out = tmp_path / "r"
    run(_scene(), out, SELF)
    render_run(out, frames="all", size_px=120)
    compare_runs(out, out).plot(out / "compare.png")
    names = sorted(p.name for p in out.iterdir())
    assert {"particles.h5", "particles.xdmf", "checkpoint.h5", "render", "compare.png"} <= set(
        names
    )
    assert _scan(out).foreign == [], names
    # the temporaries, as their writers name them
    assert is_run_file(temp_path(out / "checkpoint.h5", "0123456789ab").name)
    assert is_run_file("particles.xdmf.tmp")
    assert not is_run_file("particles.h5.bak") and not is_run_file("notes.txt")


def test_force_replaces_a_run_and_keeps_foreign_files_byte_for_byte(tmp_path, capsys):
    out = tmp_path / "r"
    run(_scene(0.004), out, SELF)
    from pnetsim.analysis import render_run

    render_run(out, frames="all", size_px=120)
    files = _foreign(out)
    stamps = {n: (out / n).stat().st_mtime_ns for n in files}
    capsys.readouterr()
    run(_scene(0.002), out, SELF, force=True)
    assert _steps(out) == [0, 10, 20]  # the new run, not the old one's 0..40
    assert _unchanged(out, files)
    assert all((out / n).stat().st_mtime_ns == t for n, t in stamps.items())
    assert sorted(p.name for p in (out / "render").iterdir()) == ["keep.txt"]  # PNGs gone
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pnetsim did not write (e.g. mine)" in err, err


def test_an_existing_run_is_refused_without_force_and_untouched(tmp_path):
    out = tmp_path / "r"
    run(_scene(), out, SELF)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for attempt in (lambda: check_run_dir(out, SELF), lambda: run(_scene(), out, SELF)):
        with pytest.raises(SimulationError, match="already holds a run; pass --restart"):
            attempt()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    (out / "particles.h5").unlink()  # a checkpoint alone is a run too
    with pytest.raises(SimulationError, match="already holds a run"):
        check_run_dir(out, SELF)


def test_a_directory_of_foreign_files_takes_a_run_and_keeps_them(tmp_path, capsys):
    files = _foreign(tmp_path)
    run(_scene(), tmp_path, SELF)
    assert _unchanged(tmp_path, files) and (tmp_path / "particles.h5").is_file()
    assert "4 entries pnetsim did not write" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (_too_big_dt(), SceneError, "exceeds the explicit stability limit"),
        (
            scene_dict(2, bodies=[_SPECK]),
            SceneError,
            "the bodies contain no particles",
        ),
    ],
)
def test_a_refused_run_creates_nothing(tmp_path, data, error, message):
    with pytest.raises(error, match=message):
        run(data, tmp_path / "a" / "b" / "r", SELF, force=True)
    assert list(tmp_path.iterdir()) == []
    # in an existing run's directory, even with force, the old run stays
    out = tmp_path / "old"
    run(_scene(), out, SELF)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(error, match=message):
        run(data, out, SELF, force=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_start_that_fails_after_preparing_removes_only_what_it_created(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        Path(args[0]).write_bytes(b"partial")  # a torn file, as a crash would leave it
        raise OSError("disk full")

    monkeypatch.setattr(pnetsim.simulation, "ParticleFile", broken)
    with pytest.raises(OSError, match="disk full"):
        run(_scene(), tmp_path / "new" / "r", SELF)
    assert list(tmp_path.iterdir()) == []  # no directory, no partial file
    # a directory it did not create stays, with what else it holds
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("x")
    with pytest.raises(OSError, match="disk full"):
        run(_scene(), mine, SELF)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]  # and no partial file
    assert (mine / "notes.txt").read_text() == "x"


def test_an_output_path_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "results"
    f.write_bytes(b"data")
    with pytest.raises(SimulationError, match="exists and is not a directory"):
        prepare_run_dir(f, SELF, force=True)
    assert f.read_bytes() == b"data"


def test_force_never_removes_a_symlinked_target(tmp_path):
    target = tmp_path / "elsewhere.h5"
    target.write_bytes(b"precious")
    out = tmp_path / "r"
    out.mkdir()
    (out / "particles.h5").symlink_to(target)
    prepare_run_dir(out, SELF, force=True)
    assert target.read_bytes() == b"precious" and not (out / "particles.h5").exists()


# --------------------------------------------------------------------------- 2 ranks


@pytest.mark.mpi
def test_force_on_all_ranks_keeps_foreign_files_and_replaces_the_run(capsys, shared_dir):
    comm = MPI.COMM_WORLD
    out = shared_dir / "r"
    run(_scene(0.004), out, comm)
    files = _foreign(out) if comm.rank == 0 else None
    files = comm.bcast(files, root=0)
    capsys.readouterr()
    run(_scene(0.002), out, comm, force=True)
    comm.Barrier()
    assert_all_ranks(_unchanged(out, files), "foreign files changed")
    assert_all_ranks(_steps(out) == [0, 10, 20], f"frames {_steps(out)}")
    err = capsys.readouterr().err
    said = "pnetsim did not write" in err
    assert_all_ranks(said == (comm.rank == 0), f"warning on rank {comm.rank}: {err!r}")


@pytest.mark.mpi
def test_refusals_are_raised_alike_on_all_ranks_and_create_nothing(shared_dir):
    comm = MPI.COMM_WORLD
    tmp = shared_dir
    try:
        run(_too_big_dt(), tmp / "r", comm, force=True)
        caught = None
    except SceneError as e:
        caught = str(e)
    comm.Barrier()
    assert_all_ranks(caught is not None and "stability limit" in caught, f"got {caught}")
    assert_all_ranks(list(tmp.iterdir()) == [], f"left {list(tmp.iterdir())}")
    run(_scene(), tmp / "r", comm)
    messages = []
    for attempt in (lambda: check_run_dir(tmp / "r", comm), lambda: run(_scene(), tmp / "r", comm)):
        try:
            attempt()
            messages.append(None)
        except SimulationError as e:
            messages.append(str(e))
    every = comm.allgather(messages)
    ok = all(m == every[0] for m in every) and all(
        m and "already holds a run" in m for m in messages
    )
    assert_all_ranks(ok, f"messages per rank {every}")
    assert_all_ranks(np.all(np.diff(_steps(tmp / "r")) > 0), "the run is intact")
