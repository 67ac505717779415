"""Checkpoints on one rank: round trip, chunked ownership, and atomicity under a crash."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from io_testdata import PARALLEL_MODES, local_part, reference_particles
from mpi4py import MPI

import pnetsim.io.checkpoint as checkpoint
from pnetsim.errors import SimulationError
from pnetsim.io import read_checkpoint, write_checkpoint
from pnetsim.particles import ParticleSet

COMM = MPI.COMM_SELF
META = {
    "step": 120,
    "time": 0.375,
    "next_frame": 7,
    "next_output_time": 0.4,
    "scene": '[materials.sand]\nmodel = "drucker_prager"\n',
}


def everything(_x: np.ndarray) -> np.ndarray:
    return np.ones(len(_x), bool)


def assert_same_particles(got: ParticleSet, want: ParticleSet) -> None:
    order = np.argsort(got.id)
    for key, a in want.arrays().items():
        b = getattr(got, key)[order]
        assert b.dtype == a.dtype, key
        np.testing.assert_array_equal(b, a, err_msg=key)


@pytest.mark.parametrize("parallel", PARALLEL_MODES)
@pytest.mark.parametrize("dim", [2, 3])
def test_checkpoint_round_trip(tmp_path, dim, parallel):
    full = reference_particles(dim, 53)
    path = tmp_path / "restart" / "checkpoint.h5"
    write_checkpoint(path, COMM, local_part(full, full.id), 53, META, parallel=parallel)
    meta, got = read_checkpoint(path, COMM, everything, chunk=10)
    assert meta == META
    assert isinstance(meta["step"], int) and isinstance(meta["scene"], str)
    assert_same_particles(got, full)
    assert got.x.flags.c_contiguous and got.state.flags.c_contiguous
    assert list(path.parent.iterdir()) == [path]  # no temporary left behind


def test_checkpoint_without_accel_restarts_at_zero_acceleration(tmp_path):
    """A checkpoint written before particles carried ``accel`` still reads; ``accel`` = 0."""
    import h5py

    full = reference_particles(2, 12)
    path = tmp_path / "checkpoint.h5"
    write_checkpoint(path, COMM, full, 12, META)
    with h5py.File(path, "r+") as f:
        del f[checkpoint.GROUP]["accel"]
    _, got = read_checkpoint(path, COMM, everything)
    assert np.array_equal(got.accel, np.zeros((12, 2)))
    full.accel[:] = 0.0
    assert_same_particles(got, full)


def test_owns_must_keep_every_particle_once(tmp_path):
    full = reference_particles(2, 30)
    path = tmp_path / "checkpoint.h5"
    write_checkpoint(path, COMM, full, 30, META)
    with pytest.raises(SimulationError, match=r"kept 15 of 30 particles.*15 kept by no rank"):
        read_checkpoint(path, COMM, lambda x: x[:, 0] < np.median(full.x[:, 0]), chunk=8)
    with pytest.raises(TypeError, match="boolean mask"):
        read_checkpoint(path, COMM, lambda x: x[:, 0])


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothing-here\.h5"):
        read_checkpoint(tmp_path / "nothing-here.h5", COMM, everything)


def test_wrong_count_is_refused(tmp_path):
    with pytest.raises(SimulationError, match="hold 9 particles"):
        write_checkpoint(tmp_path / "c.h5", COMM, reference_particles(3, 9), 10, META)
    assert not list(tmp_path.iterdir())


def test_exception_mid_write_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.h5"
    old = reference_particles(3, 40, seed=1)
    write_checkpoint(path, COMM, old, 40, META)

    calls = []

    def failing_write_rows(dset, rows, data):
        calls.append(dset.name)
        if len(calls) == 3:
            raise OSError("disk full (simulated)")
        dset[rows[0] : rows[-1] + 1] = data

    monkeypatch.setattr(checkpoint, "write_rows", failing_write_rows)
    with pytest.raises(OSError, match="simulated"):
        write_checkpoint(path, COMM, reference_particles(3, 40, seed=2), 40, {"step": 999})
    monkeypatch.undo()

    meta, got = read_checkpoint(path, COMM, everything)
    assert meta == META
    assert_same_particles(got, old)
    assert list(tmp_path.iterdir()) == [path]


CHILD = """
import sys, time
from pathlib import Path
from mpi4py import MPI
import pnetsim.io.checkpoint as checkpoint
from io_testdata import reference_particles

path, marker = Path(sys.argv[1]), Path(sys.argv[2])
real = checkpoint.write_rows
calls = []

def slow_write_rows(dset, rows, data):
    real(dset, rows, data)
    calls.append(dset.name)
    if len(calls) == 2:  # two datasets of the new checkpoint are written: die here
        marker.write_text("writing")
        time.sleep(120)

checkpoint.write_rows = slow_write_rows
checkpoint.write_checkpoint(path, MPI.COMM_WORLD, reference_particles(3, 40, seed=2), 40,
                            {"step": 999})
"""


@pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="spawns a serial MPI process")
def test_killed_mid_write_keeps_the_old_checkpoint(tmp_path):
    path = tmp_path / "checkpoint.h5"
    old = reference_particles(3, 40, seed=1)
    write_checkpoint(path, COMM, old, 40, META)

    marker = tmp_path / "marker"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OMPI_", "PMIX_"))}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    child = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(CHILD), str(path), str(marker)], env=env
    )
    try:
        deadline = time.monotonic() + 60
        while not marker.exists():
            assert child.poll() is None, "the writer exited before it was killed"
            assert time.monotonic() < deadline, "the writer never started writing"
            time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    assert list(tmp_path.glob("checkpoint.*.h5.tmp")), "the killed write left no temporary"

    meta, got = read_checkpoint(path, COMM, everything)
    assert meta == META
    assert_same_particles(got, old)

    new = reference_particles(3, 40, seed=3)
    write_checkpoint(path, COMM, new, 40, {"step": 1000})
    assert not list(tmp_path.glob("checkpoint.*.h5.tmp")), "stale temporary not removed"
    assert read_checkpoint(path, COMM, everything)[0] == {"step": 1000}
