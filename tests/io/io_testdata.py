"""Reference data for the I/O tests (imported by the test modules)."""

from __future__ import annotations

import numpy as np

from pnetsim.constitutive.model import STATE_FIELDS
from pnetsim.particles import ParticleSet

#: Both write paths. scripts/bootstrap.sh builds h5py against parallel HDF5, so the mpio path
#: is always tested; with a serial h5py those tests fail rather than skip.
PARALLEL_MODES = [False, True]


def reference_particles(dim: int, n_total: int, seed: int = 0) -> ParticleSet:
    """A full particle set, ids 0..n_total-1 in order, every field filled with distinct data."""
    rng = np.random.default_rng(seed)
    p = ParticleSet.empty(dim, n_total)
    p.id[:] = np.arange(n_total)
    p.material[:] = rng.integers(0, 4, n_total)
    p.mass[:] = rng.uniform(0.5, 1.5, n_total)
    p.vol0[:] = rng.uniform(0.1, 0.2, n_total)
    p.x[:] = rng.random((n_total, dim))
    p.v[:] = rng.normal(size=(n_total, dim))
    p.C[:] = rng.normal(size=(n_total, dim, dim))
    p.F[:] += 0.1 * rng.normal(size=(n_total, dim, dim))
    p.state[:] = rng.random((n_total, len(STATE_FIELDS)))
    p.accel[:] = rng.normal(size=(n_total, dim))
    return p


def local_ids(layout: str, n_total: int, rank: int, size: int) -> np.ndarray:
    """This rank's ids: ``interleaved`` (id % size == rank) or ``uneven`` (contiguous blocks of
    growing size, the last rank empty when there are several ranks)."""
    if layout == "interleaved":
        return np.arange(rank, n_total, size)
    if layout == "uneven":
        if size == 1:
            return np.arange(n_total)
        weights = np.arange(1, size, dtype=float)
        bounds = np.r_[0, np.round(np.cumsum(weights) / weights.sum() * n_total)].astype(int)
        bounds = np.r_[bounds, n_total]
        return np.arange(bounds[rank], bounds[rank + 1])
    raise ValueError(layout)


def local_part(full: ParticleSet, ids: np.ndarray, seed: int = 1) -> ParticleSet:
    """The particles with ``ids``, in shuffled order (writers must sort by id themselves)."""
    return full.take(np.random.default_rng(seed).permutation(ids))
