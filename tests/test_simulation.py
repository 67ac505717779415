"""Whole runs: what lands on disk, and restart = uninterrupted run."""

import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_all_ranks, petsc_options, scene_dict
from mpi4py import MPI

from pnetsim.config import scene_from_dict
from pnetsim.errors import OptionsError, SceneError, SimulationError
from pnetsim.io import list_frames, read_frame
from pnetsim.simulation import Simulation


def run(data: dict, out: Path, comm=MPI.COMM_WORLD, restart=False, **kw) -> Simulation:
    sim = Simulation(scene_from_dict(data), out, comm, restart=restart, progress="none")
    sim.run(**kw)
    sim.close()
    return sim


def _falling_block(end: float, dim: int = 2) -> dict:
    floor = "y_min" if dim == 2 else "z_min"
    body = {
        "shape": "box",
        "material": "soft",
        "lower": [0.35, 0.12, 0.35][:dim],
        "upper": [0.6, 0.3, 0.6][:dim],
        "velocity": [0.5, -1.0, 0.2][:dim],
    }
    if dim == 3:
        body["lower"][2], body["upper"][2] = 0.12, 0.3
    return scene_dict(
        dim,
        bodies=[body],
        boundary={"default": "separate", floor: "sticky"},
        time={"end": end},
        output={"interval": 0.004, "checkpoint_every": 2},
    )


def test_output_holds_initial_last_and_every_interval(tmp_path):
    run(_falling_block(0.0105), tmp_path, MPI.COMM_SELF)
    frames = list_frames(tmp_path / "particles.h5")
    times = [t for _, t, _ in frames]
    steps = [s for _, _, s in frames]
    np.testing.assert_allclose(times, [0.0, 0.004, 0.008, 0.0105], atol=1e-12)
    assert steps == [0, 40, 80, 105]
    first, last = read_frame(tmp_path / "particles.h5", 0), read_frame(tmp_path / "particles.h5")
    assert np.array_equal(first["id"], np.arange(len(first["id"])))
    assert last["step"] == 105 and last["x"].shape == first["x"].shape
    assert not np.allclose(first["x"], last["x"])
    with h5py.File(tmp_path / "particles.h5") as f:
        assert f.attrs["dim"] == 2 and f.attrs["dx"] == 1 / 32
        assert f.attrs["title"] == "test scene" and f.attrs["ranks"] == 1
    assert (tmp_path / "particles.xdmf").exists() and (tmp_path / "checkpoint.h5").exists()


def test_grid_mass_output_sums_to_the_particle_mass(tmp_path):
    data = _falling_block(0.004)
    data["output"]["grid_mass"] = True
    sim = run(data, tmp_path, MPI.COMM_SELF)
    frame = read_frame(tmp_path / "particles.h5")
    total = sim.scene.materials["soft"].rho * (1 / 64) ** 2 * len(frame["id"])  # m_q = ρ h²
    assert frame["grid_mass"].shape == (33, 33)
    np.testing.assert_allclose(frame["grid_mass"].sum(), total, rtol=1e-10)


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_restart_continues_exactly_where_the_run_stopped(dim, shared_dir):
    comm = MPI.COMM_WORLD
    tmp = shared_dir
    run(_falling_block(0.012, dim), tmp / "whole", comm)
    run(_falling_block(0.006, dim), tmp / "split", comm)  # stops, with its checkpoint at 0.006
    run(_falling_block(0.012, dim), tmp / "split", comm, restart=True)
    a, b = read_frame(tmp / "whole" / "particles.h5"), read_frame(tmp / "split" / "particles.h5")
    assert_all_ranks(a["step"] == b["step"] == 120, f"final steps {a['step']} {b['step']}")
    for key in ("x", "v", "F"):
        if comm.size == 1:
            ok = np.array_equal(a[key], b[key])  # same particle order: bitwise
        else:
            ok = np.abs(a[key] - b[key]).max() <= 1e-12 * np.abs(a[key]).max()
        assert_all_ranks(ok, f"{key} differs after restart")
    times_a = [t for _, t, _ in list_frames(tmp / "whole" / "particles.h5")]
    times_b = [t for _, t, _ in list_frames(tmp / "split" / "particles.h5")]
    assert_all_ranks(set(np.round(times_a, 9)) <= set(np.round(times_b, 9)), "frames kept")


@pytest.mark.mpi
def test_implicit_plastic_run_restarts_exactly(shared_dir):
    """Checkpoints carry what the implicit step needs (v, F^E, the plastic state)."""
    comm = MPI.COMM_WORLD
    tmp = shared_dir

    def column(end: float) -> dict:
        data = _falling_block(end)
        data["materials"] = {
            "soft": {
                "elasticity": "stvk_hencky",
                "plasticity": "drucker_prager",
                "E": 3.0e4,
                "nu": 0.3,
                "rho": 1000.0,
                "friction_angle": 35.0,
            }
        }
        data["integrator"] = {"type": "implicit", "dt": 2e-3}
        return data

    run(column(0.064), tmp / "whole", comm)
    run(column(0.032), tmp / "split", comm)
    resumed = run(column(0.064), tmp / "split", comm, restart=True)
    assert resumed.integrator.step_index == 32  # failure messages count from the run's start
    a, b = read_frame(tmp / "whole" / "particles.h5"), read_frame(tmp / "split" / "particles.h5")
    assert_all_ranks(a["step"] == b["step"] == 32, f"final steps {a['step']} {b['step']}")
    assert_all_ranks(a["plastic_strain"].max() > 1e-3, "the block yielded")
    for key in ("x", "v", "F", "log_jp", "plastic_strain"):
        scale = max(np.abs(a[key]).max(), 1e-30)
        assert_all_ranks(np.abs(a[key] - b[key]).max() <= 1e-12 * scale, f"{key} after restart")


def _failing_at(sim: Simulation, step: int) -> None:
    """Make ``sim``'s integrator fail as a diverged step does (on every rank alike) when it
    reaches ``step``."""
    real = sim.integrator.step

    def step_or_fail(dt: float) -> None:
        if sim.integrator.step_index + 1 == step:
            raise SimulationError(f"step {step}: SNES DIVERGED_LINE_SEARCH at dt = {dt:g} s.")
        real(dt)

    sim.integrator.step = step_or_fail


@pytest.mark.mpi
def test_a_failed_step_names_the_last_good_checkpoint_and_a_restart_resumes_from_it(
    shared_dir,
):
    """The Faults rule: the message names the step, the cause and the last good checkpoint;
    nothing written is lost; ``--restart`` continues from that checkpoint."""
    comm = MPI.COMM_WORLD
    tmp = shared_dir
    run(_falling_block(0.012), tmp / "whole", comm)
    out = tmp / "failed"
    sim = Simulation(scene_from_dict(_falling_block(0.012)), out, comm, progress="none")
    _failing_at(sim, 101)  # checkpoints at steps 40 and 120 (every 2 frames of 40 steps)
    message = None
    try:
        sim.run()
    except SimulationError as e:
        message = str(e)
    finally:
        sim.close()
    expected = (
        f"step 101: SNES DIVERGED_LINE_SEARCH at dt = 0.0001 s; the last good checkpoint is "
        f"{out / 'checkpoint.h5'} (step 40, t = 0.004 s): `pnetsim run <scene> --restart "
        f"{out}` resumes from it"
    )
    assert_all_ranks(message == expected, f"got {message!r}")
    assert_all_ranks(len(set(comm.allgather(message))) == 1, "the ranks disagree")
    steps = [s for _, _, s in list_frames(out / "particles.h5")]
    assert_all_ranks(steps == [0, 40, 80], f"frames on disk {steps}")  # the last at step 80
    run(_falling_block(0.012), out, comm, restart=True)
    a, b = read_frame(tmp / "whole" / "particles.h5"), read_frame(out / "particles.h5")
    assert_all_ranks(a["step"] == b["step"] == 120, f"final steps {a['step']} {b['step']}")
    for key in ("x", "v", "F"):
        ok = np.abs(a[key] - b[key]).max() <= 1e-12 * np.abs(a[key]).max()
        assert_all_ranks(ok, f"{key} differs after the restart")


def test_a_step_failing_before_the_first_checkpoint_says_where_the_frames_are(tmp_path):
    data = _falling_block(0.012)
    data["materials"]["soft"].update(
        elasticity="stvk_hencky", plasticity="drucker_prager", friction_angle=35.0
    )
    # one F0 iteration cannot meet the tolerance on the first step: a real failure
    data["integrator"] = {
        "type": "implicit", "dt": 2e-3, "max_fixed_point_iterations": 1, "max_cutbacks": 0
    }  # fmt: skip
    with pytest.raises(SimulationError) as info:
        run(data, tmp_path, MPI.COMM_SELF)
    message = str(info.value)
    assert re.match(r"step [12]: the F0 fixed-point loop reached its cap of 1 ", message)
    assert message.endswith(
        f"; no checkpoint yet (one is written every 2 frames); {tmp_path / 'particles.h5'} "
        f"holds its frames up to t = 0 s"
    )
    assert [s for _, _, s in list_frames(tmp_path / "particles.h5")] == [0]


@pytest.mark.mpi
def test_petsc_options_no_solver_read_are_named_once_the_solvers_have_read_theirs(
    capsys, shared_dir
):
    """Not only at exit: a mistyped option, or one for a solver the run does not have (GAMG's
    on a matrix-free Newton system, SNES's on an explicit run), is named on rank 0's stderr
    at the step where the solvers have read their options; the robust retry's are read only
    when a linear solve fails, so they are left to PETSc's report at exit."""
    comm = MPI.COMM_WORLD
    tmp = shared_dir
    implicit = _falling_block(0.008)
    implicit["integrator"] = {"type": "implicit", "dt": 2e-3}
    warning = re.compile(
        r"pnetsim: WARNING: step \d+: no solver of this run read the PETSc option\(s\) (.*) "
        r"\(mistyped, or for a solver it does not have\)"
    )

    def check(expected: list[str], what: str) -> None:
        found = warning.findall(capsys.readouterr().err)
        names = [found[0].split(", ")] if found else []
        wanted = [expected] if expected and comm.rank == 0 else []
        assert_all_ranks(names == wanted, f"{what}: named {names}")

    late = {"robust_mg_levels_ksp_type": "richardson"}
    with petsc_options(snes_tpye="qn", pc_gamg_threshold="0.01", **late):
        run(implicit, tmp / "matrix_free", comm)
    check(["-pc_gamg_threshold", "-snes_tpye"], "matrix-free")
    with petsc_options(pnetsim_matrix_free="false", pc_gamg_threshold="0.01", **late):
        run(implicit, tmp / "assembled", comm)  # GAMG reads it
    check([], "assembled")
    with petsc_options(snes_monitor=""):
        run(_falling_block(0.008), tmp / "explicit", comm)
    check(["-snes_monitor"], "explicit")


@pytest.mark.mpi
def test_snes_mf_steps_like_the_exact_hessian_on_every_rank(shared_dir):
    """-snes_mf (finite-difference products of ∇E, no preconditioner) minimizes the same
    energy: its run ends where the default solver's does, to the velocity tolerance over the
    run, on every rank."""
    comm = MPI.COMM_WORLD
    implicit = _falling_block(0.02)
    implicit["integrator"] = {"type": "implicit", "dt": 2e-3}
    exact = run(implicit, shared_dir / "exact", comm)
    with petsc_options(snes_mf=""):
        mf = Simulation(scene_from_dict(implicit), shared_dir / "mf", comm, progress="none")
        assert_all_ranks(mf.integrator.snes.getKSP().getPC().getType() == "none", "no PC")
        mf.run()
        mf.close()
    assert_all_ranks(mf.integrator.stats["robust_solves"] == 0, "no robust retry")
    a = read_frame(shared_dir / "exact" / "particles.h5")
    b = read_frame(shared_dir / "mf" / "particles.h5")
    assert_all_ranks(a["step"] == b["step"] == 10, f"final steps {a['step']} {b['step']}")
    # each step's velocities within tolerance · U of the minimizer, U ≤ 2 m/s over this fall
    bound = exact.integrator.settings.tolerance * 2.0 * 0.02
    err = np.abs(a["x"] - b["x"]).max()
    assert_all_ranks(err <= bound, f"positions differ by {err:.3g} m (bound {bound:.3g})")
    assert exact.integrator.stats["newton"] > 0


@pytest.mark.mpi
@pytest.mark.parametrize(
    ("error", "options", "message"),
    [
        (
            OptionsError,
            {"snes_type": "newtonlss"},
            "implicit solver: Unable to find requested SNES type",
        ),
        (
            OptionsError,
            {"ksp_rtol": "abc"},
            "implicit solver: Input string abc has no numeric value",
        ),
        (
            OptionsError,
            {"robust_pc_type": "gamgg"},
            "robust linear solver: Unable to find requested PC type",
        ),
        (
            OptionsError,
            {"da_processors_x": "5"},
            "could not set up the grid: Too many processors in X",
        ),
        (
            OptionsError,
            {"pnetsim_jacobian_per_step": "3"},
            "-pnetsim_jacobian_per_step: must be true or false",
        ),
        (OptionsError, {"pnetsim_partition": "rcb"}, "-pnetsim_partition: must be one of"),
        (OptionsError, {"pnetsim_rebalance": "0.5"}, "-pnetsim_rebalance: must be 0 (never)"),
        (SceneError, {"snes_lag_jacobian": "-2"}, "-snes_lag_jacobian: -2 keeps the run's first"),
        (
            SceneError,
            {"snes_type": "ngmres", "npc_snes_type": "newtonls"},
            "-npc_snes_type: a nonlinear",
        ),
        (SceneError, {"snes_fd": ""}, "-snes_fd: pnetsim sets its own Newton matrix"),
        (SceneError, {"snes_type": "aspin"}, "-snes_type: aspin solves on subdomains"),
        (
            SceneError,
            {"snes_mf": "", "pc_type": "jacobi"},
            "-snes_mf: PETSc's finite-difference operator",
        ),
    ],
)
def test_an_option_refused_stops_every_rank_before_the_run_writes(
    shared_dir, error, options, message
):
    """A value PETSc refuses (an OptionsError naming what was being set up and PETSc's reason)
    or a Newton-matrix option pnetsim refuses (a SceneError) is raised on every rank alike, as
    both read the options database every rank shares (so the CLI prints one line and no rank
    is left in a collective); the run directory is never created."""
    implicit = _falling_block(0.008)
    implicit["integrator"] = {"type": "implicit", "dt": 2e-3}
    out = shared_dir / "refused"
    with petsc_options(**options), pytest.raises(error) as info:
        Simulation(scene_from_dict(implicit), out, MPI.COMM_WORLD, progress="none")
    assert message in str(info.value) and "\n" not in str(info.value), info.value
    assert_all_ranks(not out.exists(), "no run directory")
