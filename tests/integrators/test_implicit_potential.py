"""The incremental potential: ∇E and the Hessian against finite differences, 1 and 2 ranks."""

import numpy as np
import pytest
from conftest import assert_all_ranks, scene_dict
from petsc4py import PETSc

from pnetsim.assembly.operator import HessianOperator
from pnetsim.boundary import Walls
from pnetsim.config import scene_from_dict
from pnetsim.integrators import ImplicitIntegrator
from pnetsim.sampling import sample_particles
from pnetsim.simulation import grid_for_scene

SAND = {
    "elasticity": "stvk_hencky",
    "plasticity": "drucker_prager",
    "E": 1.0e4,
    "nu": 0.3,
    "rho": 1000.0,
    "friction_angle": 30.0,
}

#: An elastic material (exact Newton) and a relaxed plastic one (Ψ with its expansion point).
ELASTIC_AND_RELAXED = pytest.mark.parametrize(
    "material",
    [{"elasticity": "neo_hookean", "E": 1.0e4, "nu": 0.3, "rho": 1000.0}, SAND],
    ids=["neo_hookean", "relaxed_sand"],
)


def _integrator(dim: int, material: dict, dt: float = 1e-3):
    data = scene_dict(
        dim,
        materials={"m": material},
        particles={"per_cell": 4 if dim == 2 else 8, "jitter": 0.3, "seed": 3},
        bodies=[{"shape": "box", "material": "m", "lower": [0.3] * dim, "upper": [0.45] * dim}],
        integrator={"dt": dt, "type": "implicit"},
    )
    scene = scene_from_dict(data)
    grid = grid_for_scene(scene)
    particles, _ = sample_particles(scene, grid)
    rng = np.random.default_rng(7 + grid.comm.rank)
    # A deformed, moving state, so that every term of E contributes.
    particles.F[:] += 0.05 * rng.standard_normal(particles.F.shape)
    particles.v[:] = 0.2 * rng.standard_normal(particles.v.shape)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    integ = ImplicitIntegrator.from_scene(scene, grid, particles, walls)
    integ._momentum_p2g()
    v_star = integ._predict(dt, "inertial")
    integ.potential.begin(particles, integ._material_groups(), dt, v_star, integ._held)
    if integ.relaxed:
        integ.potential.expand(particles.F + 0.02)
    return integ


def _random_vec(integ, seed: int, scale: float) -> PETSc.Vec:
    vec = integ.system.create_vec()
    rng = np.random.default_rng(seed + integ.grid.comm.rank)
    a = vec.getArray()
    a[:] = scale * rng.standard_normal(a.shape)
    a[integ._held] = 0.0
    return vec


def _shifted(x: PETSc.Vec, p: PETSc.Vec, h: float) -> PETSc.Vec:
    y = x.copy()
    y.axpy(h, p)
    return y


def _assert_gradient_is_the_derivative_of_the_objective(integ) -> None:
    """∇E · p against the central difference of E along a random p, at a random x."""
    pot = integ.potential
    x = _random_vec(integ, 1, 0.1)
    p = _random_vec(integ, 2, 1.0)
    g = integ.system.create_vec()
    pot.gradient(None, x, g)
    h = 1e-6
    fd = (pot.objective(None, _shifted(x, p, h)) - pot.objective(None, _shifted(x, p, -h))) / (
        2 * h
    )
    exact = g.dot(p)
    assert_all_ranks(abs(fd - exact) <= 1e-6 * abs(exact) + 1e-12, f"{fd} vs {exact}")


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
@ELASTIC_AND_RELAXED
def test_gradient_is_the_derivative_of_the_objective(dim, material):
    integ = _integrator(dim, material)
    _assert_gradient_is_the_derivative_of_the_objective(integ)
    integ.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_a_network_energys_gradient_is_the_derivative_of_the_objective(dim, tmp_path):
    """A PlasticityNet (random weights) on each rank's yielding particles within its training
    ranges, ψ on the others."""
    from mpi4py import MPI

    from pnetsim.constitutive import parse_material
    from pnetsim.nn import random_energy

    path = random_energy(parse_material("m", SAND, dim), tmp_path / "random.pt")  # per rank
    integ = _integrator(dim, dict(SAND, energy=str(path)))
    (energy,) = integ.potential.energies
    local = np.array([energy.yielding - energy.outside, len(integ.particles)])
    counts = integ.grid.comm.allreduce(local, MPI.SUM)  # the network's particles, all of them
    assert_all_ranks(energy.network is not None and 0 < counts[0] < counts[1], f"{counts}")
    _assert_gradient_is_the_derivative_of_the_objective(integ)
    integ.destroy()


@pytest.mark.mpi
def test_one_energy_evaluation_serves_e_and_its_gradient_at_an_iterate():
    """SNES asks for E and ∇E at every iterate: the particles' Ψ and ∂Ψ/∂F are evaluated once
    per iterate and expansion point, and a new expansion point is seen."""
    integ = _integrator(2, SAND)
    pot, energy = integ.potential, integ.potential.energies[0]
    calls = []
    evaluate = energy.evaluate
    energy.evaluate = lambda F, out=None: calls.append(1) or evaluate(F, out)
    x, g = _random_vec(integ, 1, 0.1), integ.system.create_vec()
    e = pot.objective(None, x)
    pot.gradient(None, x, g)
    assert_all_ranks(len(calls) == 1, f"{len(calls)} evaluations")
    pot.objective(None, _shifted(x, x, 0.5))
    assert_all_ranks(len(calls) == 2, f"{len(calls)} evaluations")
    pot.expand(integ.particles.F + 0.03)
    moved = pot.objective(None, x)
    assert_all_ranks(len(calls) == 3 and moved != e, f"{len(calls)} evaluations, E {moved} {e}")
    integ.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
@ELASTIC_AND_RELAXED
def test_hessian_is_the_derivative_of_the_gradient(dim, material):
    """Near F = I the elastic Hessians are SPD, so the projection changes nothing there."""
    integ = _integrator(dim, material)
    integ.particles.F[:] = np.eye(dim) + 1e-3 * (integ.particles.F - np.eye(dim))
    if integ.relaxed:
        integ.potential.expand(integ.particles.F.copy())
    pot = integ.potential
    x = _random_vec(integ, 1, 1e-3)
    p = _random_vec(integ, 2, 1.0)
    mat = integ.system.matrix()
    pot.hessian(None, x, mat, mat)
    hp = integ.system.create_vec()
    mat.mult(p, hp)
    gp, gm = integ.system.create_vec(), integ.system.create_vec()
    h = 1e-6
    pot.gradient(None, _shifted(x, p, h), gp)
    pot.gradient(None, _shifted(x, p, -h), gm)
    fd = (gp - gm) / (2 * h)
    err = (fd - hp).norm() / hp.norm()
    assert_all_ranks(err < 1e-5, f"relative error {err}")
    integ.destroy()


@pytest.mark.mpi
def test_constrained_components_have_identity_rows_and_zero_gradient():
    data_dim = 2
    integ = _integrator(data_dim, {"elasticity": "neo_hookean", "E": 1e4, "nu": 0.3, "rho": 1e3})
    # Hold a few components by hand and check rows and gradient.
    held = integ._held.copy()
    held[::7] = True
    integ.potential.set_fixed(held)
    x = _random_vec(integ, 1, 0.1)
    x.getArray()[held] = 0.0
    g = integ.system.create_vec()
    integ.potential.gradient(None, x, g)
    assert_all_ranks(np.all(g.getArray()[held] == 0.0), "held gradient entries are zero")
    mat = integ.system.matrix()
    integ.potential.hessian(None, x, mat, mat)
    e = integ.system.create_vec()
    start = e.getOwnershipRange()[0]
    e.getArray()[held] = 1.0
    y = integ.system.create_vec()
    mat.mult(e, y)
    ok = np.allclose(y.getArray()[held], 1.0) and start >= 0
    assert_all_ranks(ok, "identity rows on held components")
    integ.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
@ELASTIC_AND_RELAXED
def test_the_matrix_free_operator_is_the_assembled_matrix(dim, material):
    """H x and diag(H) of ``HessianOperator`` equal the AIJ matrix's, held components included."""
    integ = _integrator(dim, material)
    held = integ._held.copy()
    held[::5] = True
    integ.potential.set_fixed(held)
    pot = integ.potential
    x = _random_vec(integ, 1, 0.1)
    operator = HessianOperator(integ.grid, integ.system)
    shell = operator.resize()
    pot.operator = operator
    pot.hessian(None, x, shell, shell)
    mat = integ.system.matrix()
    pot.hessian(None, x, mat, mat)
    p = _random_vec(integ, 2, 1.0)
    p.getArray()[held] = 1.0  # identity rows and columns: H p = p there
    y_op, y_mat = integ.system.create_vec(), integ.system.create_vec()
    shell.mult(p, y_op)
    mat.mult(p, y_mat)
    err = (y_op - y_mat).norm() / y_mat.norm()
    assert_all_ranks(err < 1e-12, f"H p: relative difference {err}")
    d_op, d_mat = shell.getDiagonal(), mat.getDiagonal()
    err = (d_op - d_mat).norm() / d_mat.norm()
    assert_all_ranks(err < 1e-12, f"diag H: relative difference {err}")
    assert_all_ranks(np.all(d_op.getArray()[held] == 1.0), "unit diagonal on held components")
    operator.close()
    integ.destroy()
