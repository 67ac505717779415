"""The implicit integrator against analysis, the explicit ground truth, and itself on 2 ranks."""

import copy
import re
from dataclasses import replace

import numpy as np
import pytest
from conftest import ASSEMBLED, assert_all_ranks, gather_by_id, petsc_options, scene_dict
from mpi4py import MPI

from pnetsim.boundary import Walls
from pnetsim.config import scene_from_dict
from pnetsim.errors import SceneError, SimulationError
from pnetsim.integrators import ExplicitIntegrator, ImplicitIntegrator
from pnetsim.integrators.energy import RelaxedEnergy
from pnetsim.sampling import sample_particles
from pnetsim.simulation import Simulation, TimeStepping, grid_for_scene

SOFT = {"elasticity": "neo_hookean", "E": 1.0e4, "nu": 0.3, "rho": 1000.0}
SAND = {
    "elasticity": "stvk_hencky",
    "plasticity": "drucker_prager",
    "E": 3.0e4,
    "nu": 0.3,
    "rho": 1000.0,
    "friction_angle": 35.0,
}


def build(data: dict, kind: str = "implicit", comm: MPI.Comm = MPI.COMM_WORLD):
    scene = scene_from_dict(data)
    grid = grid_for_scene(scene, comm)
    particles, _ = sample_particles(scene, grid)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    cls = ImplicitIntegrator if kind == "implicit" else ExplicitIntegrator
    return scene, cls.from_scene(scene, grid, particles, walls)


def _box(dim, lower, upper, material="m", velocity=None):
    body = {"shape": "box", "material": material, "lower": lower, "upper": upper}
    if velocity is not None:
        body["velocity"] = velocity
    return body


def _flying_box(dim: int, velocity: list[float]) -> dict:
    return scene_dict(
        dim,
        materials={"m": SOFT},
        bodies=[_box(dim, [0.4] * dim, [0.5] * dim, velocity=velocity)],
        integrator={"dt": 2e-3, "type": "implicit"},
    )


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_free_fall_is_exact(dim):
    """In flight E is minimized by v* = v + Δt g with F = I: the discrete free-fall law."""
    v0 = [0.3] + [0.0] * (dim - 1)
    scene, integ = build(_flying_box(dim, v0))
    dt, n = scene.integrator.dt, 10
    x0 = gather_by_id(integ.particles)["x"]
    for _ in range(n):
        integ.step(dt)
    p = gather_by_id(integ.particles)
    g = np.asarray(scene.integrator.gravity)
    expect_x = x0 + n * dt * np.asarray(v0) + dt * dt * g * n * (n + 1) / 2
    assert_all_ranks(np.allclose(p["v"], np.asarray(v0) + n * dt * g, atol=1e-9), "velocity")
    assert_all_ranks(np.allclose(p["x"], expect_x, atol=1e-9), "position")
    assert_all_ranks(np.allclose(p["F"], np.eye(dim), atol=1e-9), "F stays I")
    assert_all_ranks(np.allclose(p["accel"], 0.0, atol=1e-9), "no force but gravity")
    integ.destroy()


@pytest.mark.mpi
def test_a_resting_body_starts_each_step_at_its_solution_from_its_previous_acceleration():
    """initial_guess = "previous": a block settled on a sticky floor carries the floor's push,
    Σ_q m_q a_q = −M g, and each step starts at v* + Δt ā = its solution: one Newton step,
    against three from v* (``inertial``), to the same positions. Across 2 ranks."""
    comm = MPI.COMM_WORLD
    runs = {}
    for guess in ("previous", "inertial"):
        data = scene_dict(
            2,
            materials={"m": dict(SOFT, E=1e5)},
            boundary={"default": "separate", "y_min": "sticky"},
            bodies=[_box(2, [0.3, 3 / 32], [0.6, 0.3])],  # across the 2-rank split
            integrator={"dt": 2e-2, "type": "implicit", "initial_guess": guess},
        )
        scene, imp = build(data, comm=comm)
        for _ in range(20):  # backward Euler damps the landing's oscillation
            imp.step(scene.integrator.dt)
        before = imp.stats["newton"]
        for _ in range(5):
            imp.step(scene.integrator.dt)
        runs[guess] = (imp.stats["newton"] - before, gather_by_id(imp.particles, comm))
        imp.destroy()
    (newton, p), (newton_inertial, q) = runs["previous"], runs["inertial"]
    g = np.asarray(scene.integrator.gravity)
    push = (p["mass"][:, None] * p["accel"]).sum(0) / p["mass"].sum()
    assert_all_ranks(np.allclose(push, -g, rtol=1e-5, atol=1e-5 * 9.81), f"mean accel {push}")
    assert_all_ranks(newton == 5 and newton_inertial >= 10, f"{newton} vs {newton_inertial}")
    err = np.abs(p["x"] - q["x"]).max()
    assert_all_ranks(err < 1e-3 * scene.domain.dx, f"positions differ by {err}")
    assert_all_ranks(np.array_equal(q["accel"], np.zeros_like(q["accel"])), "inertial: unused")


@pytest.mark.mpi
def test_matrix_free_jacobi_is_rebuilt_from_every_new_newton_matrix():
    """While a body rests the active numbering, and with it the operator's PETSc matrix, stays
    the same from step to step; each step's new A_q must still reach the preconditioner (PETSc
    rebuilds it only for a matrix of a new state): one diagonal per Newton matrix."""
    data = scene_dict(
        2,
        materials={"m": dict(SOFT, E=1e5)},
        boundary={"default": "separate", "y_min": "sticky"},
        bodies=[_box(2, [0.3, 3 / 32], [0.6, 0.3])],
        integrator={"dt": 2e-2, "type": "implicit"},
    )
    with petsc_options(pnetsim_matrix_free="true"):
        scene, imp = build(data)
    for _ in range(20):  # settled: the numbering no longer changes
        imp.step(scene.integrator.dt)
    op, mat = imp._operator, imp._operator.mat
    diagonals = []
    get_diagonal = op.getDiagonal
    op.getDiagonal = lambda m, D: (diagonals.append(1), get_diagonal(m, D))
    before = imp.potential.evaluations["hessian"]
    for _ in range(4):
        imp.step(scene.integrator.dt)
    matrices = imp.potential.evaluations["hessian"] - before
    assert_all_ranks(imp._operator.mat is mat, "the numbering changed: the test proves nothing")
    assert_all_ranks(matrices == 4 and len(diagonals) == matrices, f"{len(diagonals)} diagonals")
    imp.destroy()


def test_a_wrong_previous_acceleration_costs_no_cutback(capsys):
    """A wrong ā (an impact reverses it): without an F₀ loop Newton starts from v*, the lower
    E; with one, the step that fails from ā is retried from v*, not cut back. Free fall,
    where v* is the solution, with one F₀ iteration allowed."""
    g = np.asarray(_flying_box(2, [0.3, 0.0])["integrator"].get("gravity", [0.0, -9.81]))
    for material, retries in ((SOFT, 0), (SAND, 1)):
        data = _flying_box(2, [0.3, 0.0])
        data["materials"]["m"] = material
        data["integrator"]["max_fixed_point_iterations"] = 1
        scene, imp = build(data, comm=MPI.COMM_SELF)
        imp.particles.accel[:] = 50.0
        imp.step(scene.integrator.dt)
        assert imp.stats["inertial_retries"] == retries and imp.stats["cutbacks"] == 0
        assert retries or imp.stats["newton"] <= 1  # from ā it would take several
        err = capsys.readouterr().err
        assert ("step 1: the F0 fixed-point loop reached its cap" in err) == bool(retries)
        assert ("retrying from v* (initial_guess = inertial)" in err) == bool(retries)
        p = imp.particles
        assert np.allclose(p.v, np.array([0.3, 0.0]) + scene.integrator.dt * g, atol=1e-9)
        assert np.allclose(p.accel, 0.0, atol=1e-9)  # recorded by the step that converged
        assert ("retries from v* 1" in imp.progress_info()) == bool(retries)
        imp.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_nodes_of_negligible_mass_are_no_unknowns_and_keep_their_predicted_velocity(dim):
    """A lone particle at x/Δx = 10.5 − 1e-6 per axis gives its lowest stencil nodes a weight
    of 5e-13 per axis: they stay out of the system (singular rows in floating point) and move
    with their predicted velocity, so the lone particle's free fall stays exact (with those
    nodes at rest, its F would drift by ~1e-8 per step)."""
    from pnetsim.assembly.system import NEGLIGIBLE_MASS

    v0 = [0.3] + [0.0] * (dim - 1)
    scene, integ = build(_flying_box(dim, v0))
    p, comm = integ.particles, integ.grid.comm
    lone = np.full(dim, (10.5 - 1e-6) * scene.domain.dx)
    mine = bool(integ.grid.owns(lone[None])[0]) and len(p) > 0
    if mine:
        p.x[np.argmin(np.linalg.norm(p.x - lone, axis=1))] = lone
    assert comm.allreduce(int(mine)) == 1
    dt, n = scene.integrator.dt, 10
    integ.step(dt)  # the particle then moves off the exact position: the first step tests it
    light = integ.system.light_nodes
    m = integ._mass.getArray(readonly=True)
    m_max = comm.allreduce(float(m.max(initial=0.0)), op=MPI.MAX)
    assert comm.allreduce(len(light)) == 3**dim - 2**dim  # a 5e-13 weight on some axis
    assert_all_ranks(np.all(m[light] <= NEGLIGIBLE_MASS * m_max), "light means negligible")
    assert_all_ranks(np.all(m[integ.system.owned_nodes] > NEGLIGIBLE_MASS * m_max), "heavy")
    for _ in range(n - 1):
        integ.step(dt)
    p = gather_by_id(integ.particles)
    g = np.asarray(scene.integrator.gravity)
    assert_all_ranks(np.allclose(p["v"], np.asarray(v0) + n * dt * g, atol=1e-9), "velocity")
    assert_all_ranks(np.allclose(p["F"], np.eye(dim), atol=1e-9), "F stays I")
    integ.destroy()


def _drop(dim: int = 2, dt: float = 2e-4, **integrator) -> dict:
    return scene_dict(
        dim,
        materials={"m": SOFT},
        boundary={"default": "separate", "y_min": "sticky"},
        bodies=[_box(dim, [0.35, 0.2], [0.6, 0.4])],
        integrator={"dt": dt, "type": "implicit", **integrator},
        time={"end": 0.2},
    )


def test_elastic_drop_matches_explicit_at_small_dt():
    """Backward and symplectic Euler agree to O(Δt) on an elastic block hitting the floor."""
    data = _drop(tolerance=1e-6)
    steps = 400  # 0.08 s: falls 9 mm, then presses on the floor
    scene, imp = build(data, comm=MPI.COMM_SELF)
    _, exp = build(data, "explicit", comm=MPI.COMM_SELF)
    for _ in range(steps):
        imp.step(scene.integrator.dt)
        exp.step(scene.integrator.dt)
    a, b = gather_by_id(imp.particles, MPI.COMM_SELF), gather_by_id(exp.particles, MPI.COMM_SELF)
    dx = scene.domain.dx
    err = np.abs(a["x"] - b["x"]).max()
    assert err < 0.05 * dx, err
    assert imp.stats["cutbacks"] == 0
    imp.destroy()
    exp.destroy()


def test_large_dt_is_stable_where_explicit_is_refused():
    data = _drop(dt=1e-2)
    data["integrator"]["type"] = "explicit"
    with pytest.raises(SceneError, match="exceeds the explicit stability limit"):
        TimeStepping.for_scene(scene_from_dict(data))
    data["integrator"]["type"] = "implicit"
    scene, imp = build(data, comm=MPI.COMM_SELF)
    p0 = gather_by_id(imp.particles, MPI.COMM_SELF)
    height = p0["x"][:, 1].max() - p0["x"][:, 1].min()
    for _ in range(40):  # 0.4 s: falls, lands, settles
        imp.step(scene.integrator.dt)
    p = gather_by_id(imp.particles, MPI.COMM_SELF)
    assert np.all(np.isfinite(p["x"])) and np.all(np.isfinite(p["F"]))
    floor = scene.domain.wall_cells * scene.domain.dx
    assert p["x"][:, 1].min() > floor - scene.domain.dx  # held by the floor
    assert abs((p["x"][:, 1].max() - p["x"][:, 1].min()) - height) < 0.2 * height  # no blow-up
    assert np.abs(p["v"]).max() < 2.0  # below the impact speed sqrt(2 g h) ≈ 1.4 m/s + margin
    imp.destroy()


def test_gamg_smoother_defaults_reach_the_levels_and_the_command_line_wins():
    """The SOR smoother defaults must survive to PCSetUp (GAMG reads them there)."""

    def smoother(user: str | None) -> tuple[str, str]:
        with petsc_options(**ASSEMBLED, **({"mg_levels_ksp_type": user} if user else {})):
            scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
            imp.step(scene.integrator.dt)
            pc = imp.snes.getKSP().getPC()
            assert pc.getMGLevels() >= 2
            level = pc.getMGSmoother(1)
            kinds = level.getType(), level.getPC().getType()
            imp.destroy()
            return kinds

    assert smoother(None) == ("richardson", "sor")
    assert smoother("chebyshev")[0] == "chebyshev"


def _solver_view(imp, tmp_path) -> str:
    """What the main SNES, its KSP and PC report (petsc4py has no getter for GAMG's aggregate
    smoothing or for SNES's preconditioner lag)."""
    from petsc4py import PETSc

    path = tmp_path / "snes.txt"
    viewer = PETSc.Viewer().createASCII(str(path), comm=MPI.COMM_SELF)
    imp.snes.view(viewer)
    viewer.destroy()
    return path.read_text()


def _gamg_smooths(view: str) -> int:
    return int(view.split("Number smoothing steps to construct prolongation")[1].split()[0])


def _lag(view: str) -> int:
    """SNES's preconditioner lag (1: rebuilt with every Newton matrix)."""
    found = re.search(r"rebuilt every (\d+) new Jacobians", view)
    return int(found.group(1)) if found else 1


@pytest.mark.parametrize(
    ("E", "dt", "user", "pc", "smooths", "lag"),
    [
        (1e8, 1e-3, {}, "gamg", 0, 1),  # c Δt / Δx 12
        (1e10, 1.7e-3, {}, "gamg", 1, 1),  # 200: smoothed aggregation
        (1e10, 5e-3, {}, "cholesky", None, 3),  # 590: the lagged factorization
        (1e10, 5e-3, {"snes_lag_preconditioner": "2"}, "cholesky", None, 2),
        (1e10, 5e-3, {"pc_type": "gamg"}, "gamg", 1, 1),
        (1e10, 5e-3, {"pc_type": "gamg", "pc_gamg_agg_nsmooths": "0"}, "gamg", 0, 1),
        (1e10, 5e-3, {"snes_mf": ""}, "none", None, 1),  # no matrix: PETSc's meaning of it
    ],
)
def test_the_preconditioner_follows_the_cfl_number_and_the_command_line_wins(
    E, dt, user, pc, smooths, lag, tmp_path
):
    """2D assembled systems: GAMG, its aggregates smoothed above SMOOTHED_AGGREGATION_CFL;
    above DIRECT_SOLVER_CFL a Cholesky factorization in quotient minimum degree order,
    refactored every third Newton iteration. -pc_type and the other options win (-snes_mf
    leaves no matrix to factor), and the lag pnetsim sets is not left in the options database
    for the next solver."""
    from petsc4py import PETSc

    from pnetsim.integrators.implicit import DIRECT_SOLVER_CFL, SMOOTHED_AGGREGATION_CFL

    data = _drop(dt=dt)
    data["materials"]["m"] = {**SOFT, "E": E}
    with petsc_options(**ASSEMBLED, **user):
        scene, imp = build(data, comm=MPI.COMM_SELF)
        cfl = imp.implicit_cfl()
        assert (cfl > SMOOTHED_AGGREGATION_CFL) == (E > 1e9)
        assert (cfl > DIRECT_SOLVER_CFL) == (dt > 2e-3) == imp.direct_solver()
        imp.step(scene.integrator.dt)
        assert imp.stats["cutbacks"] == 0
        view = _solver_view(imp, tmp_path)
    assert imp.snes.getKSP().getPC().getType() == pc
    if smooths is not None:
        assert _gamg_smooths(view) == smooths
    elif pc == "cholesky":
        assert "matrix ordering: qmd" in view
    assert _lag(view) == lag
    assert not PETSc.Options().hasName("snes_lag_preconditioner")
    imp.destroy()


def test_stiff_3d_systems_keep_gamg():
    """A 3D factorization fills in as n^(4/3): GAMG (smoothed) at c Δt / Δx above the 2D
    direct solver's threshold."""
    from pnetsim.integrators.implicit import DIRECT_SOLVER_CFL

    data = scene_dict(
        3,
        materials={"m": {**SOFT, "E": 1e10}},
        bodies=[_box(3, [0.35, 0.35, 0.2], [0.6, 0.6, 0.4])],
        integrator={"dt": 5e-3, "type": "implicit"},
    )
    with petsc_options(**ASSEMBLED):
        _, imp = build(data, comm=MPI.COMM_SELF)
    assert imp.implicit_cfl() > DIRECT_SOLVER_CFL and not imp.direct_solver()
    assert imp.snes.getKSP().getPC().getType() == "gamg"
    imp.destroy()


def _stiff_drop(tolerance: float) -> dict:
    """An elastic block at E = 1e10 dropped at Δt = 5e-3 (c Δt / Δx 590): the direct solver's
    regime."""
    data = _drop(dt=5e-3, tolerance=tolerance)
    data["materials"]["m"] = {**SOFT, "E": 1e10}
    return data


def test_the_lagged_factorization_and_gamg_reach_the_same_steps():
    data = _stiff_drop(tolerance=1e-8)
    runs = []
    for user in ({}, {"pc_type": "gamg"}):
        with petsc_options(**ASSEMBLED, **user):
            scene, imp = build(data, comm=MPI.COMM_SELF)
            for _ in range(4):
                imp.step(scene.integrator.dt)
        assert imp.stats["cutbacks"] == 0
        runs.append((imp.snes.getKSP().getPC().getType(), gather_by_id(imp.particles)))
        imp.destroy()
    assert [kind for kind, _ in runs] == ["cholesky", "gamg"]
    err = np.abs(runs[0][1]["x"] - runs[1][1]["x"]).max()
    assert err < 1e-6 * scene.domain.dx, f"max position difference {err}"


@pytest.mark.mpi
def test_the_direct_solver_runs_redundantly_on_two_ranks_and_agrees_with_one():
    """PETSc's factorization is sequential: on more than one rank every rank factors the
    whole system (``redundant``), and the runs agree to the solver tolerance."""
    comm = MPI.COMM_WORLD
    data = _stiff_drop(tolerance=1e-8)
    data["bodies"][0].update(lower=[0.4, 0.2], upper=[0.6, 0.4])  # across the split at x = 0.5
    runs = []
    for c in (MPI.COMM_SELF, comm):
        with petsc_options(**ASSEMBLED):
            scene, imp = build(data, comm=c)
            for _ in range(4):
                imp.step(scene.integrator.dt)
        expected = "cholesky" if c.size == 1 else "redundant"
        assert_all_ranks(imp.snes.getKSP().getPC().getType() == expected, "the direct solver")
        assert_all_ranks(imp.stats["cutbacks"] == 0, "no cutback")
        runs.append(gather_by_id(imp.particles, c))
        imp.destroy()
    err = np.abs(runs[0]["x"] - runs[1]["x"]).max()
    assert_all_ranks(err < 1e-6 * scene.domain.dx, f"max position difference {err}")


def test_the_hessian_is_kept_per_step_only_where_the_f0_loop_runs():
    """Lagged across F₀ iterations by default; elastic (and condensed) steps stay Newton."""
    _, elastic = build(_drop(), comm=MPI.COMM_SELF)
    _, sand = build(_column(), comm=MPI.COMM_SELF)
    assert not elastic.relaxed and not elastic.potential.lag_per_step
    assert sand.relaxed and sand.potential.lag_per_step
    elastic.destroy()
    sand.destroy()


def _fail_every_first_solve(imp) -> None:
    """Make every first SNES solve of a minimization report a linear failure (the retry runs
    the real solve)."""
    from petsc4py import PETSc

    solve = imp._snes_solve
    state = {"fail": True}

    def failing_once() -> int:
        if state["fail"]:
            state["fail"] = False
            return PETSc.SNES.ConvergedReason.DIVERGED_LINEAR_SOLVE
        state["fail"] = True
        return solve()

    imp._snes_solve = failing_once


@pytest.mark.parametrize("matrix_free", ["true", "false"])
def test_the_robust_retry_survives_an_active_set_change(matrix_free):
    """The robust KSP keeps its operators between retries: a resized system must not break it
    (PETSc: "Cannot change local size of Amat after use"). Matrix-free, it preconditions the
    operator with GAMG on the matrix assembled for it."""

    data = _drop(dt=5e-3)
    data["bodies"] = [  # a disc crossing cells: the number of active nodes changes
        {"shape": "sphere", "material": "m", "center": [0.5, 0.3], "radius": 0.08,
         "velocity": [0.7, -2.0]}
    ]  # fmt: skip
    with petsc_options(pnetsim_matrix_free=matrix_free):
        scene, imp = build(data, comm=MPI.COMM_SELF)
    _fail_every_first_solve(imp)
    sizes = set()
    for _ in range(6):
        imp.step(scene.integrator.dt)
        sizes.add(imp.system.n_nodes)
    assert imp.stats["robust_solves"] == 6 and len(sizes) >= 2
    robust = imp._robust_ksp
    assert (robust.getType(), robust.getPC().getType()) == ("cg", "gamg")  # kept by the reset
    amat, pmat = robust.getOperators()
    expected = ("python", "seqaij") if imp.matrix_free else ("seqaij", "seqaij")
    assert (amat.getType(), pmat.getType()) == expected
    assert imp.snes.getKSP().getPC().getType() == ("jacobi" if imp.matrix_free else "gamg")
    imp.destroy()


@pytest.mark.parametrize("matrix_free", ["true", "false"])
def test_a_failed_linear_solve_names_how_the_robust_retry_failed(matrix_free):
    tight = {"ksp_max_it": "1", "ksp_rtol": "1e-12", "robust_ksp_max_it": "1",
             "robust_ksp_rtol": "1e-12"}  # fmt: skip
    with petsc_options(pnetsim_matrix_free=matrix_free, **tight):
        scene, imp = build(_drop(dt=5e-3, max_cutbacks=0), comm=MPI.COMM_SELF)
        with pytest.raises(
            SimulationError,
            match=r"DIVERGED_LINEAR_SOLVE \(robust CG \+ GAMG: KSP DIVERGED_MAX_IT after 1 iter",
        ):
            imp.step(scene.integrator.dt)
        imp.destroy()


def test_the_newton_matrix_is_matrix_free_up_to_an_implicit_cfl_number_and_options_win():
    """Soft scenes apply the operator with Jacobi-CG; stiff ones assemble (for GAMG, or in 2D
    above DIRECT_SOLVER_CFL the factorization)."""
    from pnetsim.integrators.implicit import MATRIX_FREE_CFL

    scene, soft = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    stiff_data = _drop(dt=1e-2)
    stiff_data["materials"]["m"] = dict(SOFT, E=1e10)
    _, stiff = build(stiff_data, comm=MPI.COMM_SELF)
    assert soft.implicit_cfl() <= MATRIX_FREE_CFL[2] < stiff.implicit_cfl()
    c = max(m.wave_speed() for m in soft.models)
    assert soft.implicit_cfl() == pytest.approx(c * 5e-3 / scene.domain.dx)
    assert soft.matrix_free and soft.snes.getKSP().getPC().getType() == "jacobi"
    assert not stiff.matrix_free and stiff.snes.getKSP().getPC().getType() == "cholesky"
    with petsc_options(**ASSEMBLED):
        _, assembled = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    assert not assembled.matrix_free
    between = {}  # c Δt / Δx = 75: matrix-free in 3D only, where assembling costs 3^d more
    for dim in (2, 3):
        data = _flying_box(dim, [0.0] * dim)
        data["integrator"]["dt"] = 0.641
        _, between[dim] = build(data, comm=MPI.COMM_SELF)
        assert MATRIX_FREE_CFL[2] < between[dim].implicit_cfl() <= MATRIX_FREE_CFL[3]
    assert between[3].matrix_free and not between[2].matrix_free
    for imp in (soft, stiff, assembled, *between.values()):
        imp.destroy()


def test_matrix_free_cg_stops_on_its_natural_norm_unless_told_otherwise():
    """Jacobi-CG on the operator: the natural norm; GAMG keeps the preconditioned one; the
    command line's norm wins, and another -ksp_type keeps its own default (and runs)."""
    from petsc4py import PETSc

    N = PETSc.KSP.NormType
    scene, soft = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    assert soft.snes.getKSP().getNormType() == N.NATURAL
    with petsc_options(**ASSEMBLED):
        _, assembled = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    assert assembled.snes.getKSP().getNormType() == N.PRECONDITIONED
    with petsc_options(ksp_norm_type="unpreconditioned"):
        _, told = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    assert told.snes.getKSP().getNormType() == N.UNPRECONDITIONED
    with petsc_options(ksp_type="gmres"):
        _, gmres = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
        gmres.step(scene.integrator.dt)
    assert gmres.snes.getKSP().getNormType() != N.NATURAL and gmres.stats["ksp"] > 0
    for imp in (soft, assembled, told, gmres):
        imp.destroy()


def test_a_preconditioner_that_needs_the_matrix_is_refused_matrix_free():
    with petsc_options(pnetsim_matrix_free="true", pc_type="gamg"):
        refused = r"-pc_type.*gamg needs the assembled matrix.*-pnetsim_matrix_free false"
        with pytest.raises(SceneError, match=refused):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)


@pytest.mark.parametrize("option", ["snes_fd", "snes_fd_color"])
def test_a_finite_difference_jacobian_is_refused_naming_the_check_to_use(option):
    """pnetsim hands SNES its own Newton matrix after the options are read, which would
    replace PETSc's finite-difference Jacobian without a word."""
    with petsc_options(**{option: ""}):
        with pytest.raises(SceneError, match=rf"-{option}:.*-snes_test_jacobian"):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)


def test_a_nonlinear_preconditioner_is_refused():
    """PETSc makes it around copies of pnetsim's matrices, stale after the first renumbering
    of the active nodes (ngmres + newtonls failed at step 2)."""
    with petsc_options(snes_type="ngmres", npc_snes_type="newtonls"):
        with pytest.raises(SceneError, match=r"-npc_snes_type: a nonlinear preconditioner"):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)


@pytest.mark.parametrize(
    ("options", "refused"),
    [
        ({"snes_type": "fas"}, "fas builds a hierarchy"),
        ({"snes_type": "nasm"}, "nasm solves on subdomains"),
        ({"snes_type": "aspin"}, "aspin solves on subdomains"),
        ({"snes_type": "patch"}, "patch solves on patches of a DMPlex"),
        ({"snes_type": "shell"}, "shell runs a solve routine set in code"),
        ({"snes_type": "newtonal"}, "newtonal continues a load parameter"),
        ({"snes_type": "composite"}, "composite runs the solvers that -snes_composite_sneses"),
        ({"snes_type": "python"}, "python runs the class that -snes_python_type"),
        (
            {"snes_type": "ngs", "pnetsim_matrix_free": "true"},
            "ngs needs the assembled Newton matrix.*-pnetsim_matrix_free false",
        ),
        ({"snes_type": "vinewtonssls"}, "vinewtonssls is a semismooth method"),
        # Cut to the trust radius, a step would pass the velocity criterion, which measures
        # the step, for a converged one (the stiff metal fell through its bar).
        ({"snes_type": "newtontr"}, "newtontr truncates Newton steps"),
        ({"snes_type": "newtontrdc"}, "newtontrdc truncates Newton steps"),
    ],
)
def test_a_snes_type_the_step_cannot_run_is_refused_before_any_output(options, refused, tmp_path):
    """Each stopped at the first step with PETSc's own message (after frame 0 was written)."""
    with petsc_options(**options):
        with pytest.raises(SceneError, match=rf"-snes_type: {refused}.*use newtonls"):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
        out = tmp_path / "run"
        with pytest.raises(SceneError, match="-snes_type"):
            Simulation(scene_from_dict(_drop(dt=5e-3)), out, comm=MPI.COMM_SELF)
        assert not out.exists()


@pytest.mark.parametrize(
    "options",
    [
        {"snes_type": "composite", "snes_composite_sneses": "newtonls,ngmres"},
        {"snes_type": "ngs", "pnetsim_matrix_free": "false"},
    ],
)
def test_a_snes_type_given_what_it_needs_runs(options):
    """The refusals above are conditional: composite with its sub-solvers, and the types that
    need the assembled matrix with it, take their steps."""
    with petsc_options(**options):
        scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
        for _ in range(2):
            imp.step(scene.integrator.dt)
        assert np.all(np.isfinite(imp.particles.x))
        assert imp.snes.getType() == options["snes_type"]
        imp.destroy()


def test_a_matrix_pnetsim_did_not_make_stops_the_step_naming_it():
    """A SNES PETSc builds around pnetsim's (FAS's levels, here a composite's member) hands the
    Newton matrix callback a matrix of its own: the step stops naming that, not an
    AttributeError deep in assembly."""
    with petsc_options(snes_type="composite", snes_composite_sneses="fas"):
        scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
        with pytest.raises(SimulationError, match=r"step 1: .*matrix pnetsim did not create"):
            imp.step(scene.integrator.dt)
        imp.destroy()


def test_a_newton_matrix_frozen_for_the_whole_run_is_refused():
    """-snes_lag_jacobian -2 (build once, never again) outlives the first renumbering of the
    active nodes: PETSc stopped on the unassembled new matrix, the operator on its old size."""
    with petsc_options(snes_lag_jacobian="-2"):
        with pytest.raises(SceneError, match=r"-snes_lag_jacobian: -2 keeps.*persists"):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)


def test_snes_mf_runs_unpreconditioned_and_refuses_a_preconditioner_that_needs_a_matrix():
    """-snes_mf: PETSc's finite-difference operator replaces both matrices, so the Jacobi
    default gives way to no preconditioner (PETSc's meaning of the option), and a
    preconditioner named on the command line that needs entries or a diagonal is refused."""
    with petsc_options(snes_mf=""):
        scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
        assert imp.snes.getKSP().getPC().getType() == "none"
        imp.step(scene.integrator.dt)
        assert imp.stats["newton"] > 0 and imp.stats["robust_solves"] == 0
        imp.destroy()
    with petsc_options(snes_mf="", pc_type="jacobi"):
        with pytest.raises(SceneError, match=r"-snes_mf:.*-pc_type jacobi needs"):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)


def test_snes_mf_fails_a_linear_solve_to_the_cutback_without_the_robust_retry(capsys):
    """The robust retry's GAMG needs a matrix, and under -snes_mf PETSc's finite-difference
    operator is the only one (PETSc stopped with "No method getinfo for Mat of type mffd"):
    a failed linear solve goes to the step's retries, saying why there was no robust one."""

    with petsc_options(snes_mf=""):
        scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    _fail_every_first_solve(imp)
    for _ in range(2):
        imp.step(scene.integrator.dt)
    assert imp.stats["robust_solves"] == 0 and imp.stats["inertial_retries"] == 2
    assert imp.snes.getJacobian()[0].getType() == "mffd"
    assert imp.snes.getKSP().getPC().getType() == "none"
    err = capsys.readouterr().err
    assert "no robust retry under -snes_mf" in err and "retrying from v*" in err
    imp.destroy()


@pytest.mark.parametrize("option", ["ksp_guess_type", "robust_ksp_guess_type"])
def test_a_ksp_initial_guess_is_refused_before_any_output(option, tmp_path):
    """PETSc's KSPGuess keeps vectors of the first system's size, which the active DOFs change
    as bodies move: refused with the option's name, not a PETSc size error steps later."""
    with petsc_options(**{option: "fischer"}):
        with pytest.raises(SceneError, match=rf"-{option}.*size"):
            build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
        out = tmp_path / "run"
        with pytest.raises(SceneError, match=f"-{option}"):
            Simulation(scene_from_dict(_drop(dt=5e-3)), out, comm=MPI.COMM_SELF)
        assert not out.exists()


def test_a_petsc_error_in_the_solve_stops_naming_the_step():
    from petsc4py import PETSc

    scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    imp.step(scene.integrator.dt)

    def broken() -> int:
        raise PETSc.Error(60)  # PETSC_ERR_ARG_SIZ, as a resized operator would raise

    imp._snes_solve = broken
    with pytest.raises(SimulationError) as info:
        imp.step(scene.integrator.dt)
    assert "step 2: PETSc failed inside the implicit solve at dt = 0.005 s: PETSc error 60;" in str(
        info.value
    )
    assert imp.step_index == 1
    imp.destroy()


def test_an_exception_in_a_callback_is_named_in_the_step_error():
    """A Python exception inside a SNES callback reaches pnetsim as PETSc's error 101, which
    has no message line of its own: the step's error names the exception instead."""
    scene, imp = build(_drop(dt=5e-3), comm=MPI.COMM_SELF)
    assert imp.matrix_free

    def broken(mat, X, Y):  # the operator's product: called by KSP only
        raise ValueError("shapes (3,) and (4,) differ")

    imp._operator.mult = broken
    with pytest.raises(SimulationError) as info:
        imp.step(scene.integrator.dt)
    assert (
        "step 1: PETSc failed inside the implicit solve at dt = 0.005 s: ValueError in a "
        "pnetsim callback: shapes (3,) and (4,) differ (PETSc error 101);" in str(info.value)
    ), info.value
    imp.destroy()


def test_a_step_the_line_search_shortened_does_not_stop_newton():
    """The velocity criterion bounds the undamped Newton step: damping every step to 5 %
    (a stand-in for a backtracking line search) must reach the undamped solve's velocities."""
    data = _drop(dt=5e-3, tolerance=1e-3)
    runs = []
    for damping in ("1.0", "0.05"):
        with petsc_options(snes_linesearch_type="basic", snes_linesearch_damping=damping,
                           snes_max_it="1000"):  # fmt: skip
            scene, imp = build(data, comm=MPI.COMM_SELF)
            imp.particles.F[:] = 1.05 * np.eye(2)  # stretched: its first step springs back
            imp.step(scene.integrator.dt)
        runs.append((imp.particles.v.copy(), imp.stats["newton"]))
        imp.destroy()
    (v_full, n_full), (v_damped, n_damped) = runs
    scale = np.abs(v_full).max()
    assert n_damped > 10 * n_full, (n_full, n_damped)  # 147 against 4
    # Stopping on the damped change λ|Y| instead leaves 20× the tolerance: 8e-3 here.
    assert np.abs(v_damped - v_full).max() < 2e-3 * scale


def test_a_shortened_newton_step_does_not_end_the_f0_loop():
    """The same for the F₀ loop, whose iterations are single Newton steps by default."""
    data = _column(tolerance=1e-3, max_fixed_point_iterations=400)
    runs = []
    for damping in ("1.0", "0.05"):
        with petsc_options(snes_linesearch_type="basic", snes_linesearch_damping=damping):
            scene, imp = build(data, comm=MPI.COMM_SELF)
            for _ in range(3):
                imp.step(scene.integrator.dt)
        runs.append((imp.particles.v.copy(), imp.stats["fixed_point"]))
        imp.destroy()
    (v_full, n_full), (v_damped, n_damped) = runs
    assert n_damped > n_full
    assert np.abs(v_damped - v_full).max() < 2e-3 * np.abs(v_full).max()


@pytest.mark.parametrize("matrix_free", ["true", "false"])
def test_newton_converges_quadratically_with_the_exact_hessian(matrix_free):
    """Exact linear solves: LU on the assembled matrix, or CG to round-off on the operator."""
    from petsc4py import PETSc

    data = _drop(dt=5e-3, tolerance=1e-14)
    with petsc_options(pnetsim_matrix_free=matrix_free):
        scene, imp = build(data, comm=MPI.COMM_SELF)
    rng = np.random.default_rng(0)
    # Stretched by 5 %: every particle's ∂²ψ/∂F² is SPD there (rotations of an unstressed
    # body are zero modes, and compression makes Neo-Hookean indefinite), so the projection
    # changes nothing and Newton is exact.
    imp.particles.F[:] = 1.05 * np.eye(2) + 0.005 * rng.standard_normal(imp.particles.F.shape)
    ksp = imp.snes.getKSP()
    if imp.matrix_free:
        ksp.setTolerances(rtol=1e-14, max_it=10_000)
    else:
        ksp.setType(PETSc.KSP.Type.PREONLY)
        ksp.getPC().setType(PETSc.PC.Type.LU)
    imp.snes.setConvergenceHistory()
    imp.step(scene.integrator.dt)
    fnorms = np.asarray(imp.snes.getConvergenceHistory()[0])
    fnorms = fnorms[fnorms > 1e-9 * fnorms[0]]
    rates = np.log(fnorms[2:] / fnorms[1:-1]) / np.log(fnorms[1:-1] / fnorms[:-2])
    assert len(fnorms) >= 3, fnorms
    assert rates[-1] > 1.6, (fnorms, rates)  # order 2 near the solution
    imp.destroy()


@pytest.mark.parametrize(
    "material",
    [
        SAND,
        {"elasticity": "neo_hookean_borden", "plasticity": "cam_clay", "E": 1.4e5, "nu": 0.2,
         "rho": 400.0, "friction_angle": 45.0, "beta": 0.3, "xi": 1.0},
        {"elasticity": "stvk_hencky", "plasticity": "von_mises", "E": 1e7, "nu": 0.3,
         "rho": 1000.0, "yield_stress": 1e4},
    ],
    ids=["drucker_prager", "cam_clay", "von_mises"],
)  # fmt: skip
def test_relaxed_energy_is_exact_at_the_expansion_point(material):
    """∂Ψ/∂F(F₀; F₀) = G(F₀) to round-off, yielding or not, with NN = ψ."""
    from pnetsim.constitutive import parse_material

    model = parse_material("m", material, 2)
    rng = np.random.default_rng(1)
    F0 = np.eye(2) + 0.2 * rng.standard_normal((200, 2, 2))
    state = model.initial_state(200)
    energy = RelaxedEnergy(model, mu_s=model.mu, regularize="all")
    energy.expand(F0, state)
    G = model.target_stress(F0, state)
    scale = np.abs(G).max()
    assert np.abs(energy.evaluate(F0)[1] - G).max() <= 1e-10 * scale
    # and the returned-mapped state is the one Z(F₀) leaves
    h = state.copy()
    model.return_map(F0.copy(), h)
    np.testing.assert_array_equal(energy.h, h)


@pytest.mark.parametrize("dim", [2, 3])
def test_relaxed_newton_matrix_adds_mu_s_on_the_yielding_particles_only(dim):
    """(∂²ψ/∂F²)₊ + μ_s I where Z(F₀) ≠ F₀ (``regularize = "plastic"``), (∂²ψ/∂F²)₊ elsewhere."""
    from pnetsim.constitutive import parse_material

    model = parse_material("m", SAND, dim)
    rng = np.random.default_rng(5)
    F0 = np.eye(dim) + 0.2 * rng.standard_normal((64, dim, dim))
    energy = RelaxedEnergy(model, mu_s=model.mu)
    energy.expand(F0, model.initial_state(64))
    assert 0 < energy.yielding < 64
    F = F0 + 0.01 * rng.standard_normal(F0.shape)
    expected = model.energy_hessian(F, project=True)
    d2 = dim * dim
    expected[:, range(d2), range(d2)] += energy.mu[:, None]
    np.testing.assert_array_equal(energy.hessian(F), expected)
    assert set(np.unique(energy.mu)) == {0.0, model.mu}


def test_one_elastic_pass_serves_the_expansion_point_and_the_iterate_at_it():
    """NN = ψ: ``expand`` evaluates ψ and its stress at F₀, and the iterate that sits there
    reuses them, across expansion points too (ψ does not depend on F₀)."""
    from pnetsim.constitutive import parse_material

    model = parse_material("m", SAND, 2)
    calls = []
    energy_and_stress = model.energy_and_stress
    model.energy_and_stress = lambda F: calls.append(1) or energy_and_stress(F)
    rng = np.random.default_rng(4)
    F0 = np.eye(2) + 0.05 * rng.standard_normal((50, 2, 2))
    energy = RelaxedEnergy(model, mu_s=model.mu)
    energy.expand(F0, model.initial_state(50))
    _, P0 = energy.evaluate(F0)
    assert len(calls) == 1
    np.testing.assert_allclose(P0, model.target_stress(F0, model.initial_state(50)), atol=1e-9)
    F = F0 + 0.01 * rng.standard_normal(F0.shape)
    psi, _ = energy.evaluate(F)
    assert len(calls) == 2
    energy.expand(F, model.initial_state(50))  # F₀ = the last iterate: nothing new to evaluate
    psi1, P1 = energy.evaluate(F)
    assert len(calls) == 2
    np.testing.assert_allclose(P1, model.target_stress(F, model.initial_state(50)), atol=1e-9)
    assert not np.array_equal(psi1, psi)  # the energy moved with its expansion point


def test_one_network_pass_serves_the_expansion_point_and_each_f(tmp_path):
    """The network runs once per F and expansion point, on the particles whose F₀ yields only:
    ``expand`` evaluates it at F₀, where the first iterate after an expansion sits, and the
    cached values are the uncached ones. Elsewhere NN = ψ, so Ψ = ψ exactly, and ψ runs on
    those particles only."""
    from pnetsim.constitutive import parse_material
    from pnetsim.nn import load_energy, random_energy

    model = parse_material("m", SAND, 2)
    network = load_energy(random_energy(model, tmp_path / "random.pt"), model)
    calls = []
    gradient = network.gradient
    network.gradient = lambda *a: calls.append(a[0].shape[0]) or gradient(*a)
    rng = np.random.default_rng(2)
    F0 = np.eye(2) + 0.02 * rng.standard_normal((50, 2, 2))  # within the model's ranges
    energy = RelaxedEnergy(model, mu_s=model.mu, network=network)
    psi_rows = []
    elastic = model.energy_and_stress
    energy.model = copy.copy(model)
    energy.model.energy_and_stress = lambda F: psi_rows.append(F.shape[0]) or elastic(F)
    energy.expand(F0, model.initial_state(50))
    yielding = energy.mu > 0
    assert 0 < energy.yielding == yielding.sum() < 50
    assert calls == [energy.yielding]
    energy.evaluate(F0)
    assert len(calls) == 1
    F = F0 + 0.01 * rng.standard_normal(F0.shape)
    psi, P = energy.evaluate(F)
    assert calls == [energy.yielding] * 2
    assert psi_rows == [50 - energy.yielding] * 2
    nn, dnn = model.energy_and_stress(F)
    nn[yielding], dnn[yielding] = gradient(F[yielding], energy.F0[yielding], energy.h[yielding])
    dF = F - energy.F0
    expected = nn - np.einsum("qij,qij->q", energy.L, F) + 0.5 * energy.mu * (dF * dF).sum((1, 2))
    np.testing.assert_allclose(psi, expected, rtol=1e-13, atol=1e-13 * np.abs(expected).max())
    expected = dnn - energy.L + energy.mu[:, None, None] * dF
    np.testing.assert_allclose(P, expected, rtol=1e-13, atol=1e-13 * np.abs(expected).max())
    psi_elastic, P_elastic = model.energy_and_stress(F)
    np.testing.assert_allclose(psi[~yielding], psi_elastic[~yielding], rtol=1e-12)
    np.testing.assert_allclose(P[~yielding], P_elastic[~yielding], rtol=1e-12, atol=1e-9)
    energy.evaluate(F + 1e-3)  # another F
    assert len(calls) == 3
    energy.expand(F, model.initial_state(50))  # a new expansion point: F + 1e-3 is evaluated anew
    before = len(calls)
    energy.evaluate(F + 1e-3)
    assert len(calls) == before + 1


def test_outside_its_training_ranges_the_network_gives_way_to_psi(tmp_path):
    """A yielding particle whose F₀ lies outside the model's log-stretch range uses NN = ψ
    (the network would extrapolate there), counted in ``outside``; Ψ stays exact at F₀ on
    every particle."""
    from pnetsim.constitutive import parse_material
    from pnetsim.nn import load_energy, random_energy

    model = parse_material("m", SAND, 2)
    network = load_energy(random_energy(model, tmp_path / "random.pt"), model)
    rng = np.random.default_rng(2)
    F0 = np.eye(2) + 0.02 * rng.standard_normal((50, 2, 2))  # within the model's ranges
    state = model.initial_state(50)
    energy = RelaxedEnergy(model, mu_s=model.mu, network=network)
    energy.expand(F0, state)
    yielding = np.flatnonzero(energy.mu > 0)
    assert energy.outside == 0 and len(yielding) > 4
    far = yielding[:3]
    F0[far] *= 1e3  # log-stretches of about 7: beyond any range
    energy.expand(F0, state)
    assert energy.outside == 3
    outside = network.outside(energy.F0, energy.h)
    assert set(np.flatnonzero(outside & (energy.mu > 0))) == set(far)
    F = F0 * (1.0 + 0.01 * rng.standard_normal(F0.shape))
    _, P = energy.evaluate(F)
    nn, dnn = model.energy_and_stress(F)  # NN = ψ on the far particles …
    near = np.setdiff1d(yielding, far)  # … and the network on the other yielding ones
    nn[near], dnn[near] = network.gradient(F[near], energy.F0[near], energy.h[near])
    dF = F - energy.F0
    expected = dnn - energy.L + energy.mu[:, None, None] * dF
    np.testing.assert_allclose(P, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
    G = model.target_stress(energy.F0, state)
    _, P0 = energy.evaluate(energy.F0)
    np.testing.assert_allclose(P0, G, rtol=1e-9, atol=1e-9 * np.abs(G).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_network_newton_matrix_is_the_network_hessian_where_it_runs(tmp_path, dim):
    """``hessian = "network"``: (∂²NN/∂F²)₊ + μ_s I on the yielding particles within the
    network's ranges, (∂²ψ/∂F²)₊ (+ μ_s I where yielding) on the others, where NN = ψ."""
    from pnetsim.constitutive import parse_material
    from pnetsim.integrators.energy import project_spd
    from pnetsim.nn import load_energy, random_energy

    model = parse_material("m", SAND, dim)
    network = load_energy(random_energy(model, tmp_path / "random.pt"), model)
    rng = np.random.default_rng(3)
    F0 = np.eye(dim) + 0.02 * rng.standard_normal((40, dim, dim))
    energy = RelaxedEnergy(model, mu_s=model.mu, network=network, hessian="network")
    energy.expand(F0, model.initial_state(40))
    q = (energy.mu > 0) & ~network.outside(energy.F0, energy.h)  # where the network runs
    assert 0 < q.sum() < 40
    F = F0 + 0.01 * rng.standard_normal(F0.shape)
    expected = model.energy_hessian(F, project=True)
    expected[q] = project_spd(network.hessian(F[q], energy.F0[q], energy.h[q]))
    d2 = dim * dim
    expected[:, range(d2), range(d2)] += energy.mu[:, None]
    np.testing.assert_allclose(
        energy.hessian(F), expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max()
    )


def _column(dim: int = 2, **integrator) -> dict:
    return scene_dict(
        dim,
        materials={"m": SAND},
        boundary={"default": "separate", "y_min": "sticky"},
        particles={"per_cell": 4, "jitter": 0.25, "seed": 1},
        bodies=[_box(dim, [0.4, 3 / 32], [0.55, 0.5])],
        integrator={"dt": 1e-3, "type": "implicit", **integrator},
        time={"end": 0.1},
    )


def test_the_potential_tallies_the_yielding_share_of_every_expansion_point():
    """``potential.yielding`` (the bench's ``yld``): each F₀ iteration expands once per step's
    particle set, and the yielding count is the particles whose F₀ the return mapping moves."""
    scene, imp = build(_column(), comm=MPI.COMM_SELF)
    for _ in range(30):
        imp.step(scene.integrator.dt)
    assert imp.stats["cutbacks"] == 0 and imp.stats["inertial_retries"] == 0
    tally = imp.potential.yielding
    assert tally["relaxed"] == len(imp.particles) * imp.stats["fixed_point"]
    assert 0 < tally["yielding"] < tally["relaxed"]
    (energy,) = imp.energies
    assert energy.yielding == int(np.count_nonzero(energy.mu))  # the last expansion point's


def test_sand_column_at_the_deck_step_converges_and_collapses():
    scene, imp = build(_column(), comm=MPI.COMM_SELF)
    x0 = gather_by_id(imp.particles, MPI.COMM_SELF)["x"]
    for _ in range(200):  # 0.2 s, about one collapse time sqrt(H/g)
        imp.step(scene.integrator.dt)
    p = gather_by_id(imp.particles, MPI.COMM_SELF)
    assert imp.stats["cutbacks"] == 0
    assert np.all(np.isfinite(p["x"])) and np.all(np.isfinite(p["F"]))
    assert p["x"][:, 1].max() < x0[:, 1].max() - 2 * scene.domain.dx  # the top came down
    assert np.ptp(p["x"][:, 0]) > np.ptp(x0[:, 0]) + 2 * scene.domain.dx  # and it spread
    imp.destroy()


def test_converged_fixed_point_balances_momentum_with_return_mapped_stresses():
    """At the end of the F₀ loop, ∇E with F₀ = F(v) is the true residual m(v − v*) + f(G)."""
    scene, imp = build(_column(tolerance=1e-9, max_fixed_point_iterations=400), comm=MPI.COMM_SELF)
    for _ in range(5):
        imp.step(scene.integrator.dt)
    imp._momentum_p2g()
    imp._solve(scene.integrator.dt, "previous")
    pot = imp.potential
    pot.expand(pot.deform(imp._X))
    pot.gradient(None, imp._X, imp._G)
    r = imp._G.getArray()
    momentum = pot.mass * np.abs(pot.v_star).max()
    assert np.abs(r).max() <= 1e-6 * momentum.max(), np.abs(r).max() / momentum.max()
    imp.destroy()


METAL = {
    "elasticity": "stvk_hencky",
    "plasticity": "von_mises",
    "E": 1.0e5,
    "nu": 0.3,
    "rho": 1000.0,
    "yield_stress": 300.0,
    "hardening_modulus": 2.0e3,
}


def test_condensed_von_mises_is_the_f0_loop_fixed_point_in_one_solve():
    """energy = "condensed" (∂W/∂F = G exactly) and the F₀ loop with NN = ψ solve one step."""

    def drop(energy: str) -> dict:
        data = scene_dict(
            2,
            materials={"m": METAL | {"energy": energy}},
            boundary={"default": "separate", "y_min": "sticky"},
            bodies=[_box(2, [0.35, 3 / 32], [0.6, 0.3], velocity=[0.0, -1.0])],
            integrator={"dt": 1e-3, "type": "implicit", "tolerance": 1e-8,
                        "max_fixed_point_iterations": 400},
            time={"end": 0.1},
        )  # fmt: skip
        return build(data, comm=MPI.COMM_SELF)

    (scene, loop), (_, condensed) = drop("elastic"), drop("condensed")
    for _ in range(5):  # lands on the sticky floor at 1 m/s and flattens plastically
        loop.step(scene.integrator.dt)
        condensed.step(scene.integrator.dt)
    a, b = (
        gather_by_id(loop.particles, MPI.COMM_SELF),
        gather_by_id(condensed.particles, MPI.COMM_SELF),
    )
    assert a["state"][:, 1].max() > 1e-3  # it yielded
    assert np.abs(a["x"] - b["x"]).max() < 1e-5 * scene.domain.dx
    assert condensed.stats["fixed_point"] == condensed.stats["steps"]  # no F₀ loop
    assert loop.stats["fixed_point"] > 2 * loop.stats["steps"]
    loop.destroy()
    condensed.destroy()


def test_the_secant_tangent_carries_a_stiff_impact_the_consistent_one_crawls_through():
    """E = 1e10 at Δt = 1e-2 (the inertia h = ρΔx²/Δt² is 1e-7 of the stiffness): a ball
    lands on a von Mises bar with energy = "condensed". Both Newton matrices minimize the same
    W, so the particles end where they do alike; the consistent tangent's zero radial curvature
    on plastic particles makes the line search cut its steps (bench/README.md: at full scale it
    stalled at every Δt tried), the secant one (the default) takes about full steps."""
    metal = METAL | {"E": 1e10, "yield_stress": 8e4, "hardening_modulus": 0.0}
    ball = {"elasticity": "stvk_hencky", "E": 1e10, "nu": 0.3, "rho": 2000.0}
    data = scene_dict(
        2,
        materials={"m": metal | {"energy": "condensed"}, "ball": ball},
        boundary={"default": "separate", "y_min": "sticky"},
        bodies=[
            _box(2, [0.2, 3 / 32], [0.8, 0.25]),
            {"shape": "sphere", "material": "ball", "center": [0.5, 0.25 + 0.1 + 1 / 32],
             "radius": 0.1, "velocity": [0.0, -2.0]},
        ],
        integrator={"dt": 1e-2, "type": "implicit", "tolerance": 1e-3},
        time={"end": 0.1},
    )  # fmt: skip
    runs = {}
    for tangent in ("secant", "consistent"):
        with petsc_options(pnetsim_condensed_tangent=tangent, **ASSEMBLED):
            scene, imp = build(data, comm=MPI.COMM_SELF)
            for _ in range(3):  # the ball lands, dents the bar and stops
                imp.step(scene.integrator.dt)
            counts = dict(imp.stats) | imp.potential.evaluations
            runs[tangent] = gather_by_id(imp.particles, MPI.COMM_SELF), counts
            imp.destroy()
    (a, secant), (b, consistent) = runs["secant"], runs["consistent"]
    assert a["state"][:, 1].max() > 10 * 8e4 / 1e10  # plastic strain ≫ σ_Y/E
    assert np.abs(a["v"]).max() < 1e-2  # the ball stopped (it came in at 2 m/s)
    assert np.abs(a["x"] - b["x"]).max() < 1e-2 * scene.domain.dx
    assert secant["cutbacks"] == consistent["cutbacks"] == 0
    assert 2 * secant["newton"] < consistent["newton"]
    assert secant["objective"] <= 2.5 * secant["newton"] < consistent["objective"] / 1.5


@pytest.mark.parametrize("nesting", ["solve", "newton"])
@pytest.mark.parametrize("anderson", [0, 5])
def test_designs_reach_the_same_step(nesting, anderson):
    """F₀ loop around solves or around Newton steps, plain or Anderson-mixed: one fixed point."""
    ref_scene, ref = build(
        _column(tolerance=1e-7, max_fixed_point_iterations=400), comm=MPI.COMM_SELF
    )
    scene, imp = build(
        _column(tolerance=1e-7, nesting=nesting, anderson_depth=anderson,
                max_fixed_point_iterations=400),
        comm=MPI.COMM_SELF,
    )  # fmt: skip
    for _ in range(3):
        ref.step(ref_scene.integrator.dt)
        imp.step(scene.integrator.dt)
    a, b = gather_by_id(ref.particles, MPI.COMM_SELF), gather_by_id(imp.particles, MPI.COMM_SELF)
    assert np.abs(a["x"] - b["x"]).max() < 1e-6 * scene.domain.dx
    ref.destroy()
    imp.destroy()


def test_the_f0_loop_mixes_in_the_norm_of_the_node_masses():
    """Anderson's least squares weighs each velocity DOF by its node's mass."""
    scene, imp = build(_column(tolerance=1e-4), comm=MPI.COMM_SELF)
    weights = []
    mix = imp._anderson.mix
    imp._anderson.mix = lambda x, phi, weight=None: weights.append(weight) or mix(x, phi, weight)
    imp.step(scene.integrator.dt)
    assert weights and all(w is imp.system.dof_mass for w in weights)
    imp.destroy()


@pytest.mark.mpi
def test_the_volume_criterion_weighs_each_node_change_by_the_share_of_its_cell_filled():
    """criterion = "volume": a change of 1 m/s at DOF i counts as φ_i = min(1, V_i/Δx^d). With
    one material V_i = m_i/ρ, so the globally lightest DOF (2 ranks) counts m_i/(ρΔx^d) and
    the heaviest, inside the column, 1."""
    comm = MPI.COMM_WORLD
    scene, imp = build(_column(criterion="volume"), comm=comm)
    imp.step(scene.integrator.dt)  # numbers the DOFs and sets the weights
    m, full = imp.system.dof_mass, SAND["rho"] * scene.domain.dx**2
    lo = comm.allreduce((float(m.min(initial=np.inf)), comm.rank), op=MPI.MINLOC)
    hi = comm.allreduce((float(m.max(initial=0.0)), comm.rank), op=MPI.MAXLOC)
    x = np.zeros_like(m)
    for mass, owner in (lo, hi):
        dv = x.copy()
        if comm.rank == owner:
            dv[np.flatnonzero(m == mass)[0]] = 1.0
        change, expect = imp._change(dv, x), min(1.0, mass / full)
        assert_all_ranks(np.isclose(change, expect, rtol=1e-9), f"{change} vs {expect}")
    assert lo[0] / full < 0.1 <= 1.0 <= hi[0] / full  # both ends of the range are tested
    imp.settings = replace(imp.settings, criterion="velocity")
    imp._predict(scene.integrator.dt, "inertial")
    dv = x.copy()
    if comm.rank == lo[1]:
        dv[np.flatnonzero(m == lo[0])[0]] = 1.0
    assert_all_ranks(imp._change(dv, x) == 1.0, "velocity: every node counts alike")
    imp.destroy()


def test_the_fixed_point_monitor_prints_each_iteration_and_the_dofs_above_tolerance(capsys):
    """-pnetsim_fixed_point_monitor: one line per F₀ iteration, numbered within its step, with
    the weighted change, the tolerance and how many DOFs exceed it; the last line of a step is
    below the tolerance. Each step's count is kept for the progress line's maximum."""
    import re

    from petsc4py import PETSc

    opts = PETSc.Options()
    opts.setValue("pnetsim_fixed_point_monitor", True)
    try:
        scene, imp = build(_column(), comm=MPI.COMM_SELF)
    finally:
        opts.delValue("pnetsim_fixed_point_monitor")
    imp.step(scene.integrator.dt)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "F0 iteration" in ln]
    assert len(lines) == imp.stats["fixed_point"] >= 2
    pattern = r"max phi \|dv\| = (\S+) m/s \(tolerance (\S+); (\d+) of (\d+) DOFs above\)"
    parsed = [re.search(pattern, ln) for ln in lines]
    assert all(parsed), lines
    change, tol, above, total = (float(g) for g in parsed[-1].groups())
    assert change <= tol and above == 0 and total == imp.system.n_nodes * 2
    assert float(parsed[0].group(3)) > 0  # the first iteration moves the column
    numbers = [int(re.search(r"step 1, F0 iteration (\d+):", ln).group(1)) for ln in lines]
    assert numbers == list(range(1, len(lines) + 1))
    # the step's count is kept, and the progress line names the most in one step
    imp.step(scene.integrator.dt)
    assert imp.fixed_point_counts[0] == len(lines) and len(imp.fixed_point_counts) == 2
    most = max(imp.fixed_point_counts)
    info = imp.progress_info()
    assert f"(max {most})" in info and imp.fixed_point_counts == [], info
    imp.destroy()


def test_the_volume_criterion_reaches_the_same_step_when_tight():
    """Both criteria bound the same fixed point: at a tight tolerance they agree."""
    runs = [
        build(_column(tolerance=1e-7, criterion=c, max_fixed_point_iterations=400),
              comm=MPI.COMM_SELF)
        for c in ("velocity", "volume")
    ]  # fmt: skip
    for _ in range(3):
        for scene, imp in runs:
            imp.step(scene.integrator.dt)
    a, b = (gather_by_id(imp.particles, MPI.COMM_SELF) for _, imp in runs)
    assert np.abs(a["x"] - b["x"]).max() < 1e-6 * runs[0][0].domain.dx
    for _, imp in runs:
        imp.destroy()


@pytest.mark.mpi
def test_matrix_free_and_assembled_newton_reach_the_same_steps():
    """The same Newton steps, whichever way H is applied: positions agree to the tolerance."""
    data = _column(tolerance=1e-7)  # above the energy line search's resolution (docs/scenes.md)
    data["bodies"][0].update(lower=[0.42, 3 / 32], upper=[0.62, 0.4])  # across the split
    runs = []
    for matrix_free in ("true", "false"):
        with petsc_options(pnetsim_matrix_free=matrix_free, ksp_rtol="1e-10"):
            scene, imp = build(data)
        for _ in range(5):
            imp.step(scene.integrator.dt)
        runs.append(gather_by_id(imp.particles))
        assert_all_ranks(imp.stats["cutbacks"] == 0, "no cutback")
        imp.destroy()
    err = np.abs(runs[0]["x"] - runs[1]["x"]).max()
    assert_all_ranks(err < 1e-6 * scene.domain.dx, f"max position difference {err}")


def _assert_one_and_two_ranks_agree(data: dict, steps: int, matrix_free: bool) -> None:
    """Step ``data`` on one rank and on all of them: positions to 1e-6 Δx, the accelerations
    (the next initial guess) to 1e-5, particles on every rank, the Newton matrix as
    ``matrix_free`` says."""
    comm = MPI.COMM_WORLD
    scene, serial = build(data, comm=MPI.COMM_SELF)
    _, par = build(data, comm=comm)
    assert_all_ranks(par.matrix_free == matrix_free, f"matrix_free is {par.matrix_free}")
    for _ in range(steps):
        serial.step(scene.integrator.dt)
        par.step(scene.integrator.dt)
    a, b = gather_by_id(serial.particles, MPI.COMM_SELF), gather_by_id(par.particles, comm)
    err = np.abs(a["x"] - b["x"]).max()
    assert_all_ranks(err < 1e-6 * scene.domain.dx, f"max position difference {err}")
    err = np.abs(a["accel"] - b["accel"]).max() / np.abs(a["accel"]).max()
    assert_all_ranks(err < 1e-5, f"relative accel difference {err}")
    assert_all_ranks(len(par.particles) > 0 or comm.size == 1, "every rank holds particles")
    serial.destroy()
    par.destroy()


@pytest.mark.mpi
def test_one_and_two_ranks_agree_to_the_solver_tolerance():
    data = _column(tolerance=1e-7)  # above the energy line search's resolution (docs/scenes.md)
    data["bodies"][0].update(lower=[0.42, 3 / 32], upper=[0.62, 0.4])  # across the split
    _assert_one_and_two_ranks_agree(data, steps=8, matrix_free=True)


@pytest.mark.mpi
def test_one_and_two_ranks_agree_in_3d():
    """The 3D matrix-free path (its products, the gather of F(v), the stress scatter) on a
    sand block across the ranks' split (PETSc cuts this grid along y, between the nodes at
    y = 0.5 and 0.5625): positions and accelerations as on one rank."""
    data = scene_dict(
        3,
        domain={"size": [1.0, 1.0, 1.0], "dx": 1.0 / 16},
        materials={"m": SAND},
        boundary={"default": "separate", "z_min": "sticky"},
        particles={"per_cell": 8, "jitter": 0.25, "seed": 1},
        bodies=[_box(3, [0.4, 0.45, 3 / 16], [0.62, 0.75, 0.5])],
        integrator={"dt": 1e-3, "type": "implicit", "tolerance": 1e-7, "gravity": [0, 0, -9.81]},
        time={"end": 0.1},
    )
    _assert_one_and_two_ranks_agree(data, steps=5, matrix_free=True)


def test_a_body_resting_on_a_separating_floor_stays_and_one_moving_away_leaves():
    data = scene_dict(
        2,
        materials={"m": dict(SOFT, E=1e6)},  # stiff: its elastic settling is slow
        boundary={"default": "separate"},
        bodies=[_box(2, [0.3, 3 / 32], [0.5, 0.2]), _box(2, [0.6, 3 / 32], [0.8, 0.2])],
        integrator={"dt": 5e-3, "type": "implicit"},
    )
    scene, imp = build(data, comm=MPI.COMM_SELF)
    p = imp.particles
    right = p.x[:, 0] > 0.55
    p.v[right, 1] = 1.0  # the right block is thrown upwards
    floor = scene.domain.wall_cells * scene.domain.dx
    for _ in range(10):
        imp.step(scene.integrator.dt)
    q = gather_by_id(imp.particles, MPI.COMM_SELF)
    resting = q["x"][:, 0] < 0.55
    assert q["x"][resting, 1].min() > floor - 0.5 * scene.domain.dx  # did not sink
    assert q["x"][resting, 1].min() < floor + scene.domain.dx  # did not lift off
    assert np.abs(q["v"][resting, 1]).max() < 0.05
    assert q["x"][~resting, 1].min() > floor + 0.02  # left the floor
    imp.destroy()


@pytest.mark.parametrize("E,warns", [(1e10, True), (1e7, False)])
def test_a_tolerance_looser_than_the_yield_strain_is_a_warning(E, warns, capfd):
    """A falling von Mises block at 2 m/s, Δt = 1e-3, Δx = 1/32, tolerance 1e-2: a velocity
    error of 2 cm/s is a strain error of 6.4e-4 per step, 80x σ_Y/E at E = 1e10 (a warning,
    once), a tenth of it at E = 1e7 (none). A sand column never warns (no yield strain)."""
    metal = {"elasticity": "stvk_hencky", "plasticity": "von_mises", "E": E, "nu": 0.3,
             "rho": 1000.0, "yield_stress": 8e4}  # fmt: skip
    data = scene_dict(
        2,
        materials={"metal": metal},
        bodies=[_box(2, [0.4, 0.3], [0.6, 0.5]) | {"material": "metal", "velocity": [0.0, -2.0]}],
        integrator={"dt": 1e-3, "type": "implicit", "tolerance": 1e-2},
    )
    scene, imp = build(data, comm=MPI.COMM_SELF)
    (model,) = imp.models
    assert model.yield_strain() == pytest.approx(8e4 / E)
    for _ in range(2):
        imp.step(scene.integrator.dt)
    err = capfd.readouterr().err
    assert len(imp.tolerance_warnings) == int(warns)
    assert err.count("WARNING") == int(warns)
    if warns:
        assert "material 'metal'" in err and "yield strain" in err and "step 1" in err
        assert f"pnetsim: WARNING: {imp.tolerance_warnings[0]}" in err  # kept for the bench
    else:
        assert imp.tolerance_warnings == []
    imp.destroy()
    scene, sand = build(_column(), comm=MPI.COMM_SELF)
    sand.step(scene.integrator.dt)
    assert sand.tolerance_warnings == [] and sand.models[0].yield_strain() is None
    sand.destroy()


@pytest.mark.parametrize(
    "options,named",
    [
        ({}, None),
        ({"ksp_rtol": "0.05"}, None),  # tighter than the default: fine
        ({"ksp_rtol": "0.3"}, "-ksp_rtol lets CG stop at a relative residual of up to 0.3"),
        ({"snes_ksp_ew": ""}, "-snes_ksp_ew lets CG stop at a relative residual of up to 0.9"),
        ({"snes_ksp_ew": "", "snes_ksp_ew_rtol0": "0.1", "snes_ksp_ew_rtolmax": "0.1"}, None),
    ],
)
def test_a_linear_tolerance_looser_than_the_default_is_a_warning(options, named, capfd):
    """CG stopped early shortens the Newton step the convergence test measures: -ksp_rtol
    above 0.1, or Eisenstat-Walker tolerances that may exceed it, warn once a run (and
    once only across a rebuilt integrator), on stderr and for the bench."""
    with petsc_options(**ASSEMBLED, **options):
        scene, imp = build(_drop(), comm=MPI.COMM_SELF)
        for _ in range(2):
            imp.step(scene.integrator.dt)
    err = capfd.readouterr().err
    if named is None:
        assert imp.solver_warning is None and "WARNING" not in err, err
    else:
        assert named in imp.solver_warning and "default 0.1" in imp.solver_warning
        assert err.count(f"pnetsim: WARNING: {imp.solver_warning}") == 1, err
        with petsc_options(**ASSEMBLED, **options):
            _, rebuilt = build(_drop(), comm=MPI.COMM_SELF)
        rebuilt.continue_from(imp)
        rebuilt.step(scene.integrator.dt)
        assert "WARNING" not in capfd.readouterr().err
        assert rebuilt.solver_warning == imp.solver_warning
        rebuilt.destroy()
    imp.destroy()


def test_an_integrator_that_has_not_stepped_counts_no_dofs():
    """What the bench records when a warm-up on a copy failed before the timed integrator
    numbered its nodes (it raised AttributeError there)."""
    scene, imp = build(_drop(), comm=MPI.COMM_SELF)
    assert imp.system.n_nodes == 0 and imp.system.n_local == 0
    imp.step(scene.integrator.dt)
    assert imp.system.n_nodes > 0
    imp.destroy()


def test_the_solved_speed_bound_reads_the_nodes_with_mass_only():
    """``ActiveSystem.max_speed`` (the off-grid check's reach) equals the largest |v| per axis
    over the whole grid vector after a step, friction applied: other nodes hold zero."""
    data = _drop(dt=2e-3)
    data["boundary"].update(y_min="slip", friction={"default": 0.5})
    data["bodies"][0].update(lower=[0.35, 0.1], upper=[0.6, 0.3], velocity=[1.5, -1.0])
    scene, imp = build(data, comm=MPI.COMM_SELF)
    for _ in range(6):  # lands on the floor and slides on it
        imp.step(scene.integrator.dt)
        g = imp.grid.global_view(imp._mom).reshape(-1, 2)
        full = np.abs(g).max(axis=0)
        assert full.min() > 0.1
        assert np.array_equal(imp.system.max_speed(imp._mom), full)
    # light nodes (mass ≤ 1e-10 of the heaviest: no unknowns) count too, and may be fastest
    from pnetsim.assembly.system import ActiveSystem

    system = ActiveSystem(imp.grid)
    mass = imp.grid.create_global(scalar=True)
    m = mass.getArray()
    m[[10, 11, 500]] = 1.0
    m[[700, 701]] = 1e-14
    system.update(mass)
    assert system.owned_nodes.size == 3 and system.light_nodes.size == 2
    v = imp.grid.create_global()
    system.to_grid(np.arange(6.0) - 3.0, v, np.array([[0.5, -9.0], [7.0, 0.25]]))
    assert np.array_equal(system.max_speed(v), [7.0, 9.0])
    assert np.array_equal(
        system.max_speed(v), np.abs(imp.grid.global_view(v).reshape(-1, 2)).max(axis=0)
    )
    imp.destroy()


def test_a_missing_model_file_is_refused_before_any_output(tmp_path):
    data = _column()
    data["materials"]["m"] = dict(SAND, energy="no_such_model.pt")
    scene = scene_from_dict(data, base_dir=tmp_path)
    out = tmp_path / "run"
    with pytest.raises(SceneError, match=r"materials\.m\.energy"):
        Simulation(scene, out, comm=MPI.COMM_SELF)
    assert not out.exists()


def test_a_step_that_cannot_converge_is_retried_then_stops_naming_the_step():
    data = _column(max_fixed_point_iterations=1, max_cutbacks=1, tolerance=1e-12)
    scene, imp = build(data, comm=MPI.COMM_SELF)
    with pytest.raises(SimulationError, match=r"step 1: the F0 fixed-point loop reached its cap"):
        for _ in range(3):
            imp.step(scene.integrator.dt)
    imp.destroy()


def test_a_trained_model_runs_and_particles_outside_its_range_are_reported():
    """The shipped sand model drives the F₀ loop; F₀ beyond its training box is a warning."""
    from pathlib import Path

    model = Path(__file__).resolve().parents[2] / "models" / "sand2d.pt"
    data = _column()
    data["materials"]["m"] = dict(SAND, E=3.537e5, energy=str(model))  # the model's material
    scene = scene_from_dict(data)
    grid = grid_for_scene(scene, MPI.COMM_SELF)
    particles, _ = sample_particles(scene, grid)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    imp = ImplicitIntegrator.from_scene(scene, grid, particles, walls)
    imp.step(scene.integrator.dt)
    assert "outside the model's training range" not in imp.progress_info()
    imp.particles.F[: len(imp.particles) // 4] *= 1.6  # far beyond any sand's log-stretch range
    imp.step(scene.integrator.dt / 100)
    assert "WARNING" in imp.progress_info()
    imp.destroy()


def _fling_after(imp, attempts: int) -> list[float]:
    """Make the first ``attempts`` converged solves end with the heaviest node's x velocity at
    1e5 m/s (on every rank), as a spurious fixed point would; returns the particles' x at
    each sabotaged G2P's start."""
    solve, seen = imp._solve, []

    def flinging(dt, guess):
        solve(dt, guess)
        if len(seen) < attempts:
            seen.append(imp.particles.x.copy())
            mass = imp.grid.global_view(imp._mass, 1).ravel()
            if mass.size:
                imp.grid.global_view(imp._mom).reshape(-1, imp.grid.dim)[np.argmax(mass), 0] = 1e5

    imp._solve = flinging
    return seen


@pytest.mark.mpi
def test_velocities_that_would_fling_particles_off_the_grid_fail_the_step_and_are_undone(capsys):
    """The step is retried (from v*, then with Δt/2) from the particles as they were: the
    result equals a step from v* that nobody sabotaged."""
    data = _drop(dt=2e-3)
    scene, imp = build(data)
    _, clean = build(data | {"integrator": data["integrator"] | {"initial_guess": "inertial"}})
    dt = scene.integrator.dt
    for integ in (imp, clean):
        integ.step(dt)
    seen = _fling_after(imp, 1)
    imp.step(dt)
    clean.step(dt)
    assert_all_ranks(imp.stats["inertial_retries"] == 1, f"{imp.stats}")
    a, b = gather_by_id(imp.particles), gather_by_id(clean.particles)
    err = max(np.abs(a[k] - b[k]).max() for k in ("x", "v", "F"))
    assert_all_ranks(err < 1e-12, f"the retry started from the undone G2P: {err}")
    said = re.search(
        r"move \d+ particle\(s\) off the grid; retrying from v\*", capsys.readouterr().err
    )
    assert_all_ranks(len(seen) == 1 and (MPI.COMM_WORLD.rank > 0 or bool(said)), "logged")
    # Flung at every attempt: the cutbacks run out, and the run stops naming the cause.
    _fling_after(imp, 100)
    with pytest.raises(SimulationError, match=r"off the grid at dt = .* after 4 cutback\(s\)"):
        imp.step(dt)
    imp.destroy()
    clean.destroy()
