"""Restart checkpoints: the full distributed particle set in one HDF5 file, written atomically.

Layout: root attributes are the caller's ``meta`` (step, time, next frame index, scene text,
...), stored verbatim; group ``particles`` holds one dataset per :class:`ParticleSet` field
(``id, material, mass, vol0, x, v, C, F, tau, state, accel``), rows ordered by id, and attributes
``n_total``, ``dim``, ``state_fields`` (the column names of ``state``) and ``format``.

Atomicity: the file is written under a fresh temporary name next to ``path``, synced to disk,
and only then renamed onto ``path`` by rank 0 (``os.replace`` is atomic on POSIX). A run
killed at any point leaves either the previous checkpoint or the new one, never a torn file.

Reading is chunked: every rank scans the positions ``chunk`` rows at a time and keeps the
rows its ``owns`` mask selects, so no rank holds all particles at once.
"""

from __future__ import annotations

import errno
import os
import uuid
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
from mpi4py import MPI

from pnetsim.constitutive.model import STATE_FIELDS
from pnetsim.errors import SimulationError
from pnetsim.io.particle_file import (
    check_rows,
    clean_attr,
    fsync_path,
    guarded,
    in_turn,
    on_root,
    resolve_parallel,
    same_path,
    set_attrs,
    to_id_blocks,
    write_rows,
)
from pnetsim.particles import ParticleSet

FORMAT = "pnetsim-checkpoint-1"
GROUP = "particles"
#: Fields a checkpoint may lack (written before they existed); they restart at zero.
OPTIONAL_FIELDS = ("accel",)


def _specs(dim: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """Row shape and dtype of each ParticleSet field."""
    vec, mat = (dim,), (dim, dim)
    return {
        "id": ((), np.int64),
        "material": ((), np.int32),
        "mass": ((), np.float64),
        "vol0": ((), np.float64),
        "x": (vec, np.float64),
        "v": (vec, np.float64),
        "C": (mat, np.float64),
        "F": (mat, np.float64),
        "tau": (mat, np.float64),
        "state": ((len(STATE_FIELDS),), np.float64),
        "accel": (vec, np.float64),
    }


def temp_path(path: Path, token: str) -> Path:
    """Where a checkpoint is written before it is renamed onto ``path``."""
    return path.with_suffix(f".{token}.h5.tmp")


def _remove_stale(path: Path) -> None:
    """Delete temporary files left by interrupted writes of this checkpoint."""
    for stale in path.parent.glob(f"{path.stem}.*.h5.tmp"):
        stale.unlink(missing_ok=True)


def write_checkpoint(
    path: Path,
    comm: MPI.Comm,
    particles: ParticleSet,
    n_total: int,
    meta: dict,
    parallel: bool | None = None,
) -> None:
    """Write every rank's particles and ``meta`` to ``path``, atomically. Collective.

    ``meta`` is taken from rank 0. ``parallel`` chooses the ``mpio`` driver as in
    :class:`~pnetsim.io.particle_file.ParticleFile` (``None``: when h5py supports it).
    """
    path = same_path(comm, Path(path))
    parallel = resolve_parallel(parallel)
    meta = comm.bcast(dict(meta), root=0)
    dim = particles.dim
    dims = comm.allgather(dim)
    if len(set(dims)) != 1:
        raise ValueError(f"ranks hold particles of different dimensions: {dims}")
    order = check_rows(comm, particles.id, n_total, f"checkpoint {path}")
    rows = particles.id[order]
    local = {k: a[order] for k, a in particles.arrays().items()}
    specs = _specs(dim)

    def prepare() -> str:
        path.parent.mkdir(parents=True, exist_ok=True)
        return uuid.uuid4().hex[:12]

    tmp = temp_path(path, on_root(comm, prepare))

    def create(f: h5py.File) -> h5py.Group:
        set_attrs(f, meta, "checkpoint meta")
        g = f.create_group(GROUP)
        g.attrs["format"] = FORMAT
        g.attrs["n_total"] = int(n_total)
        g.attrs["dim"] = dim
        g.attrs["state_fields"] = list(STATE_FIELDS)
        for key, (tail, dtype) in specs.items():
            g.create_dataset(key, (n_total, *tail), dtype=dtype)
        return g

    def fill(g: h5py.Group, rows: np.ndarray, local: dict[str, np.ndarray]) -> None:
        for key, data in local.items():
            write_rows(g[key], rows, data)

    try:
        if parallel:
            lo, blocks = to_id_blocks(comm, rows, local, n_total)
            block_rows = np.arange(lo, lo + len(blocks["id"]))
            with h5py.File(tmp, "w", driver="mpio", comm=comm) as f:
                g = create(f)  # collective metadata operations
                guarded(comm, lambda: fill(g, block_rows, blocks))
            guarded(comm, lambda: fsync_path(tmp), comm.rank == 0)
        else:

            def turn() -> None:
                with h5py.File(tmp, "w" if comm.rank == 0 else "r+") as f:
                    fill(create(f) if comm.rank == 0 else f[GROUP], rows, local)
                fsync_path(tmp)

            in_turn(comm, turn)
    except BaseException:
        if comm.rank == 0:
            tmp.unlink(missing_ok=True)  # a killed run leaves it; the next write removes it
        raise
    comm.Barrier()  # every rank's rows are on disk before the rename

    def publish() -> None:
        os.replace(tmp, path)
        fsync_path(path.parent)  # make the rename itself durable
        _remove_stale(path)

    guarded(comm, publish, comm.rank == 0)


def read_checkpoint(
    path: Path,
    comm: MPI.Comm,
    owns: Callable[[np.ndarray], np.ndarray],
    chunk: int = 1 << 20,
) -> tuple[dict, ParticleSet]:
    """The checkpoint's ``meta`` and this rank's particles. Collective.

    ``owns(x)`` maps positions ``(n, d)`` to a boolean mask of the rows this rank keeps. Every
    particle must be kept by exactly one rank; otherwise :class:`SimulationError` is raised on
    every rank with the counts.
    """
    path = same_path(comm, Path(path))
    if not on_root(comm, path.is_file):
        raise FileNotFoundError(
            errno.ENOENT, "checkpoint to restart from does not exist", str(path)
        )
    if chunk < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    with h5py.File(path, "r") as f:  # every rank reads on its own; no collective I/O needed
        meta = {k: clean_attr(v) for k, v in f.attrs.items()}
        g = f[GROUP]
        n_total = int(g.attrs["n_total"])
        dim = int(g.attrs["dim"])
        stored = [clean_attr(s) for s in g.attrs["state_fields"]]
        columns = _state_columns(path, stored)
        parts: dict[str, list[np.ndarray]] = {
            k: [g[k][0:0]] for k in ParticleSet.field_names() if k in g or k not in OPTIONAL_FIELDS
        }
        claims = np.zeros(3, np.int64)  # kept here; kept by no rank; kept by several ranks
        examples: list[int] = []
        for a in range(0, n_total, chunk):
            b = min(a + chunk, n_total)
            x = g["x"][a:b]
            mask = guarded(comm, lambda x=x: _mask(owns, x))
            owners = np.empty(b - a, np.int32)
            comm.Allreduce(mask.astype(np.int32), owners, op=MPI.SUM)
            bad = np.flatnonzero(owners != 1)
            claims += (int(mask.sum()), int(np.sum(owners == 0)), int(np.sum(owners > 1)))
            if len(examples) < 5:
                examples.extend((bad[: 5 - len(examples)] + a).tolist())
            sel = np.flatnonzero(mask)
            if len(sel) == 0:
                continue
            for key in parts:
                parts[key].append(x[sel] if key == "x" else g[key][a:b][sel])
    counts = comm.allgather(int(claims[0]))
    if claims[1] or claims[2] or sum(counts) != n_total:
        raise SimulationError(
            f"read_checkpoint {path}: owns() kept {sum(counts)} of {n_total} particles over "
            f"{comm.size} ranks (per rank {counts}); {claims[1]} kept by no rank, {claims[2]} "
            f"by several (e.g. ids {examples}); every particle must be kept by exactly one rank"
        )
    arrays = {k: np.ascontiguousarray(np.concatenate(p)) for k, p in parts.items()}
    state = np.zeros((len(arrays["id"]), len(STATE_FIELDS)))
    for j_file, j in enumerate(columns):
        state[:, j] = arrays["state"][:, j_file]
    arrays["state"] = state
    for key in OPTIONAL_FIELDS:
        if key not in arrays:
            shape, dtype = _specs(dim)[key]
            arrays[key] = np.zeros((len(arrays["id"]), *shape), dtype)
    if arrays["x"].shape[1:] != (dim,):
        raise SimulationError(f"{path}: positions have shape {arrays['x'].shape}, dim is {dim}")
    return meta, ParticleSet(**arrays)


def _state_columns(path: Path, stored: list[str]) -> list[int]:
    """Where each stored state column goes in ``STATE_FIELDS`` (missing ones start at 0)."""
    unknown = [s for s in stored if s not in STATE_FIELDS]
    if unknown:
        raise SimulationError(
            f"{path}: checkpoint has state fields {unknown} that this pnetsim does not know "
            f"(it has {list(STATE_FIELDS)})"
        )
    return [STATE_FIELDS.index(s) for s in stored]


def _mask(owns: Callable[[np.ndarray], np.ndarray], x: np.ndarray) -> np.ndarray:
    mask = np.asarray(owns(x))
    if mask.shape != (len(x),) or mask.dtype != np.bool_:
        raise TypeError(
            f"owns(x) must return a boolean mask of shape ({len(x)},), got {mask.dtype} "
            f"{mask.shape}"
        )
    return mask
