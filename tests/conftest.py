"""Shared test helpers.

Tests marked ``mpi`` run under ``mpiexec -n 2 python -m pytest -m mpi`` and are written to
pass at any rank count. Their assertions are collective (``assert_all_ranks``), so a failure
on one rank fails every rank instead of leaving the other blocked in a collective.
"""

from __future__ import annotations

import gc
import getpass
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from mpi4py import MPI


def pytest_configure(config: pytest.Config) -> None:
    """Under ``mpiexec``, give each rank its own base temporary directory: pytest's default
    one is numbered per run and cleaned of old runs, which two ranks started together would
    race for (one warned that it could not remove the other's directory). A directory all
    ranks share is the ``shared_dir`` fixture."""
    comm = MPI.COMM_WORLD
    if comm.size > 1 and config.option.basetemp is None:
        root = Path(tempfile.gettempdir()) / f"pytest-of-{getpass.getuser()}"
        config.option.basetemp = str(root / f"pnetsim-{comm.size}-ranks-rank{comm.rank}")


def assert_all_ranks(ok: bool, message: str = "", comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Fail on every rank if ``ok`` is false on any rank, naming the failing ranks."""
    flags = comm.allgather((bool(ok), message))
    bad = [(rank, msg) for rank, (good, msg) in enumerate(flags) if not good]
    if bad:
        pytest.fail("; ".join(f"rank {rank}: {msg}" for rank, msg in bad), pytrace=False)


@pytest.fixture
def comm() -> MPI.Comm:
    return MPI.COMM_WORLD


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A temporary directory made by rank 0 and seen by every rank (``tmp_path`` differs per
    rank), removed after the test. Collective."""
    comm = MPI.COMM_WORLD
    path = Path(comm.bcast(tempfile.mkdtemp(prefix="pnetsim-") if comm.rank == 0 else None))
    yield path
    comm.Barrier()
    if comm.rank == 0:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(autouse=True)
def _collective_teardown():
    """PETSc destructors are collective: collect and synchronize between tests."""
    yield
    gc.collect()
    MPI.COMM_WORLD.Barrier()


@contextmanager
def petsc_options(**values: str) -> Iterator[None]:
    """Set PETSc options (``ksp_max_it="1"``: no leading dash) for the ``with`` block only."""
    from petsc4py import PETSc

    opts = PETSc.Options()
    for key, value in values.items():
        opts.setValue(key, value)
    try:
        yield
    finally:
        for key in values:
            opts.delValue(key)


#: The assembled Newton matrix with GAMG, for tests of GAMG's settings on soft test scenes
#: (whose implicit CFL number makes the matrix-free operator the default).
ASSEMBLED = {"pnetsim_matrix_free": "false"}


def gather_by_id(particles, comm: MPI.Comm = MPI.COMM_WORLD) -> dict:
    """All ranks' particles, concatenated and sorted by id (every rank gets the result)."""
    import numpy as np

    parts = comm.allgather(particles.arrays())
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(out["id"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def load_script(path: str):
    """The repository script at ``path`` (e.g. ``"bench/step_parts.py"``) as a module, for
    tests that call its functions or ``main``."""
    import importlib.util

    file = Path(__file__).resolve().parents[1] / path
    spec = importlib.util.spec_from_file_location(file.stem + "_script", file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def scene_dict(dim: int = 2, **sections) -> dict:
    """A small valid scene (elastic block in a 32-cell box); ``sections`` replace whole tables."""
    lower = [0.3] * dim
    upper = [0.6] * dim
    base = {
        "title": "test scene",
        "domain": {"size": [1.0] * dim, "dx": 1.0 / 32},
        "boundary": {"default": "slip"},
        "particles": {"per_cell": 4 if dim == 2 else 8},
        "materials": {"soft": {"elasticity": "neo_hookean", "E": 1.0e4, "nu": 0.3, "rho": 1000.0}},
        "bodies": [{"shape": "box", "material": "soft", "lower": lower, "upper": upper}],
        "integrator": {"dt": 1e-4},
        "time": {"end": 0.01},
        "output": {"interval": 0.005},
    }
    base.update(sections)
    return base
