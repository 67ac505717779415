"""Anderson mixing of the F₀ loop (``pnetsim.integrators.anderson``)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_all_ranks
from mpi4py import MPI

from pnetsim.integrators.anderson import Anderson

N = 40


def _problem():
    """A contracting affine map Φ(x) = A x + b (spectral radius 0.9) and positive weights."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((N, N)))
    A = Q @ np.diag(np.linspace(0.1, 0.9, N)) @ Q.T
    return A, rng.standard_normal(N), rng.uniform(0.01, 10.0, N)


def _iterate(phi, x, steps, comm, weight=None):
    mixer = Anderson(3, comm)
    for _ in range(steps):
        x = mixer.mix(x, phi(x), weight)
    return x


@pytest.mark.mpi
def test_mixing_in_a_weighted_norm_is_plain_mixing_of_scaled_variables():
    """With weights w, the iterates are those of unweighted mixing of y = √w x, whose map is
    √w Φ(y / √w): γ minimizes ‖f − ΔF γ‖_W. The DOFs are split over the ranks."""
    comm = MPI.COMM_WORLD
    A, b, w = _problem()
    mine = np.array_split(np.arange(N), comm.size)[comm.rank]
    s = np.sqrt(w)

    def phi(x_mine):  # the whole map, evaluated from the gathered iterate
        x = np.concatenate(comm.allgather(x_mine))
        return (A @ x + b)[mine]

    def phi_scaled(y_mine):
        y = np.concatenate(comm.allgather(y_mine))
        return (s * (A @ (y / s) + b))[mine]

    x0 = np.ones(N)
    x = _iterate(phi, x0[mine], 6, comm, w[mine])
    y = _iterate(phi_scaled, (s * x0)[mine], 6, comm)
    assert_all_ranks(np.allclose(s[mine] * x, y, rtol=1e-10, atol=1e-12), "weighted ≠ scaled")
    plain = _iterate(phi, x0[mine], 6, comm)
    assert_all_ranks(not np.allclose(x, plain, rtol=1e-6), "the weights changed nothing")


def test_weighted_mixing_finds_the_fixed_point():
    A, b, w = _problem()
    x_star = np.linalg.solve(np.eye(N) - A, b)
    x = _iterate(lambda x: A @ x + b, np.zeros(N), 40, MPI.COMM_SELF, w)
    plain = np.zeros(N)
    for _ in range(40):
        plain = A @ plain + b
    assert np.abs(x - x_star).max() < 1e-3 * np.abs(plain - x_star).max()
