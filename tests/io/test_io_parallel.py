"""Distributed writes and restarts (``mpiexec -n 2 python -m pytest -m mpi``; any rank count).

Ranks hold interleaved ids (id % size == rank) or uneven contiguous blocks with the last rank
empty; both h5py modes must produce the same file, rows ordered by id.
"""

from __future__ import annotations

import meshio
import numpy as np
import pytest
from conftest import assert_all_ranks
from io_testdata import (
    PARALLEL_MODES,
    local_ids,
    local_part,
    reference_particles,
)
from mpi4py import MPI

from pnetsim.constitutive.model import STATE_FIELDS
from pnetsim.errors import SimulationError
from pnetsim.io import (
    GridBlock,
    ParticleFile,
    list_frames,
    read_checkpoint,
    read_frame,
    write_checkpoint,
)

pytestmark = pytest.mark.mpi
COMM = MPI.COMM_WORLD
N = 301  # interleaved on 2 ranks: ~150 runs per rank, the point-selection path


def frame_mismatches(got: dict, want, time: float, step: int) -> list[str]:
    bad = []
    if got["time"] != time or got["step"] != step:
        bad.append(f"time/step {got['time']}/{got['step']}")
    fields = {"id": want.id, "x": want.x, "v": want.v, "F": want.F, "material": want.material}
    fields |= {name: want.state[:, j] for j, name in enumerate(STATE_FIELDS)}
    bad += [k for k, a in fields.items() if not np.array_equal(got[k], a)]
    return bad


def x_slab_block(full: np.ndarray, rank: int, size: int) -> GridBlock | None:
    """This rank's slab of a (z, y, x) node array, split along x; None when it is empty."""
    nx = full.shape[-1]
    bounds = np.linspace(0, nx, size + 1).astype(int)
    lo, hi = bounds[rank], bounds[rank + 1]
    if hi == lo:
        return None
    start = (int(lo),) + (0,) * (full.ndim - 1)
    return GridBlock(full[..., lo:hi].copy(), start, full.shape[::-1])


@pytest.mark.parametrize("parallel", PARALLEL_MODES)
@pytest.mark.parametrize("layout", ["interleaved", "uneven"])
@pytest.mark.parametrize("dim", [2, 3])
def test_distributed_frames(shared_dir, dim, layout, parallel):
    rank, size = COMM.rank, COMM.size
    ids = local_ids(layout, N, rank, size)
    nodes = (7, 5, 4)[:dim]
    mass = np.random.default_rng(5).random(nodes[::-1])
    fulls = [reference_particles(dim, N, seed=s) for s in range(3)]
    path = shared_dir / "particles.h5"
    with ParticleFile(path, COMM, dim, N, attrs={"dim": dim}, parallel=parallel) as out:
        for frame, full in enumerate(fulls[:2]):
            block = x_slab_block(mass, rank, size) if frame == 0 else None
            out.write_frame(frame, 0.1 * frame, frame, local_part(full, ids, seed=rank), block)
        out.write_frame(1, 0.15, 2, local_part(fulls[2], ids, seed=rank + 7))  # replace
        frames = out.frames()
        driver = out._file.driver if parallel else None
    assert_all_ranks(frames == [(0, 0.0, 0), (1, 0.15, 2)], f"frames {frames}")
    assert_all_ranks(driver == ("mpio" if parallel else None), f"driver {driver}")

    bad = frame_mismatches(read_frame(path, 0), fulls[0], 0.0, 0)
    bad += frame_mismatches(read_frame(path, 1), fulls[2], 0.15, 2)
    got_mass = read_frame(path, 0)["grid_mass"]
    if not np.array_equal(got_mass, mass):
        bad.append("grid_mass")
    assert_all_ranks(not bad, f"mismatched {bad}")

    with ParticleFile(path, COMM, dim, N, mode="a", parallel=parallel) as out:
        out.truncate_after(0)
        out.write_frame(2, 0.2, 3, local_part(fulls[1], ids))
    frames = list_frames(path)
    assert_all_ranks(frames == [(0, 0.0, 0), (2, 0.2, 3)], f"frames {frames}")
    bad = frame_mismatches(read_frame(path), fulls[1], 0.2, 3)
    assert_all_ranks(not bad, f"mismatched {bad}")


@pytest.mark.parametrize("parallel", PARALLEL_MODES)
def test_xdmf_written_by_rank_zero_reads_back(shared_dir, parallel):
    ids = local_ids("interleaved", N, COMM.rank, COMM.size)
    full = reference_particles(3, N)
    with ParticleFile(shared_dir, COMM, 3, N, parallel=parallel) as out:
        out.write_frame(0, 0.0, 0, local_part(full, ids))
        out.write_frame(5, 0.5, 50, local_part(full, ids))
    ok, msg = True, ""
    if COMM.rank == 0:
        with meshio.xdmf.TimeSeriesReader(shared_dir / "particles.xdmf") as reader:
            points, _ = reader.read_points_cells()
            times = [reader.read_data(k)[0] for k in range(reader.num_steps)]
            _, data, _ = reader.read_data(1)
        ok = np.array_equal(points, full.x) and times == [0.0, 0.5]
        ok = ok and np.array_equal(data["F"], full.F) and np.array_equal(data["v"], full.v)
        msg = f"times {times}"
    assert_all_ranks(ok, msg)


def slab_owner(lo: float, hi: float, last: bool):
    """owns(x): x[:, 0] in [lo, hi), the last slab closed at the top."""

    def owns(x: np.ndarray) -> np.ndarray:
        return (x[:, 0] >= lo) & ((x[:, 0] <= hi) if last else (x[:, 0] < hi))

    return owns


@pytest.mark.parametrize("parallel", PARALLEL_MODES)
@pytest.mark.parametrize("split", ["even", "last_rank_empty"])
def test_checkpoint_restart_by_position(shared_dir, split, parallel):
    rank, size = COMM.rank, COMM.size
    full = reference_particles(3, N, seed=3)
    meta = {"step": 40, "time": 0.2, "next_frame": 3, "scene": "[grid]\n"}
    path = shared_dir / "checkpoint.h5"
    write_checkpoint(
        path, COMM, local_part(full, local_ids("interleaved", N, rank, size)), N, meta, parallel
    )
    owners = size if split == "even" or size == 1 else size - 1
    edges = np.linspace(0.0, 1.0, owners + 1)
    if rank < owners:
        owns = slab_owner(edges[rank], edges[rank + 1], rank == owners - 1)
    else:
        owns = slab_owner(2.0, 3.0, False)  # owns nothing, still reads and reduces
    got_meta, got = read_checkpoint(path, COMM, owns, chunk=64)

    want = full.take(np.flatnonzero(owns(full.x)))
    order = np.argsort(got.id)
    bad = [k for k, a in want.arrays().items() if not np.array_equal(getattr(got, k)[order], a)]
    assert_all_ranks(got_meta == meta and not bad, f"meta {got_meta}, mismatched {bad}")
    counts = COMM.allgather(len(got))
    assert_all_ranks(sum(counts) == N, f"counts {counts}")
    if split == "last_rank_empty" and size > 1:
        assert_all_ranks(counts[-1] == 0, f"counts {counts}")


def test_overlapping_owners_fail_on_every_rank(shared_dir):
    full = reference_particles(2, N)
    path = shared_dir / "checkpoint.h5"
    write_checkpoint(
        path, COMM, local_part(full, local_ids("uneven", N, COMM.rank, COMM.size)), N, {}
    )

    def everything(x: np.ndarray) -> np.ndarray:
        return np.ones(len(x), bool)

    if COMM.size == 1:
        _, got = read_checkpoint(path, COMM, everything)
        assert len(got) == N
        return
    with pytest.raises(SimulationError, match=f"{N} by several"):
        read_checkpoint(path, COMM, everything, chunk=100)


def test_failure_on_one_rank_raises_everywhere(shared_dir):
    """A rank with bad input must not leave the others waiting in a collective."""
    full = reference_particles(2, N)
    ids = local_ids("uneven", N, COMM.rank, COMM.size)
    part = local_part(full, ids)
    with ParticleFile(shared_dir, COMM, 2, N) as out:
        if COMM.rank == COMM.size - 1:
            bad_block = GridBlock(np.zeros((3, 3)), (10, 0), (4, 4))
        else:
            bad_block = GridBlock(np.zeros((1, 1)), (0, 0), (4, 4))
        with pytest.raises((ValueError, SimulationError), match="outside the grid"):
            out.write_frame(0, 0.0, 0, part, grid_mass=bad_block)
        out.write_frame(0, 0.0, 0, part)  # the file is still usable
    assert_all_ranks(list_frames(shared_dir) == [(0, 0.0, 0)])


@pytest.mark.parametrize("parallel", PARALLEL_MODES)
def test_fewer_particles_than_ranks(shared_dir, parallel):
    full = reference_particles(3, 1)
    part = full if COMM.rank == 0 else full.take(np.arange(0))
    with ParticleFile(shared_dir, COMM, 3, 1, parallel=parallel) as out:
        out.write_frame(0, 0.0, 0, part)
    write_checkpoint(shared_dir / "c.h5", COMM, part, 1, {"step": 1}, parallel=parallel)
    _, got = read_checkpoint(shared_dir / "c.h5", COMM, lambda x: np.full(len(x), COMM.rank == 0))
    bad = frame_mismatches(read_frame(shared_dir), full, 0.0, 0)
    assert_all_ranks(not bad and len(got) == (COMM.rank == 0), f"mismatched {bad}")


@pytest.mark.skipif(COMM.size == 1, reason="needs two ranks holding the same id")
@pytest.mark.parametrize("parallel", [p for p in PARALLEL_MODES if p is not False])
def test_id_held_by_two_ranks_is_refused(shared_dir, parallel):
    ids = local_ids("interleaved", N, COMM.rank, COMM.size)
    if COMM.rank == 1:
        ids = np.r_[0, ids[ids != N - 1]] if N - 1 in ids else np.r_[0, ids[1:]]
    part = reference_particles(2, N).take(ids)
    with ParticleFile(shared_dir, COMM, 2, N, parallel=parallel) as out:
        with pytest.raises(SimulationError, match="by several ranks"):
            out.write_frame(0, 0.0, 0, part)
