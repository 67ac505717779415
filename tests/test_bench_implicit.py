"""The implicit benchmark's scene cases: each builds, and a changed Δx keeps bodies on the floor."""

import subprocess
import sys

import pytest
from conftest import load_script

from pnetsim.bench_implicit import (
    RECORD_PREFIX,
    ROOT,
    SCENES,
    _load,
    _overrides,
    check_sets,
    elastic_case,
    random_like,
    split_worker_output,
    summarize_runs,
    warm_up_on_copy,
)
from pnetsim.errors import PnetsimError, worker_reason


@pytest.mark.parametrize("case", sorted(SCENES))
def test_every_case_builds_its_scene(case):
    c = SCENES[case]
    scene = _load(ROOT / c.path, c.dt, c.dx_factor, c.stiffness)
    assert scene.integrator.type == "implicit" and scene.integrator.dt == c.dt
    assert c.steps > 0 and c.explicit_steps > 0


def test_a_stiffened_case_scales_E_and_the_yield_stress_alike():
    """metal2d_e10: every material ten times as stiff, the metal's yield strain unchanged."""
    base = _load(ROOT / "runs/metal2d.toml", 1e-3, 1.0)
    c = SCENES["metal2d_e10"]
    stiff = _load(ROOT / c.path, c.dt, c.dx_factor, c.stiffness)
    for name in base.material_names:
        a, b = base.materials[name], stiff.materials[name]
        assert b.E == pytest.approx(10.0 * a.E) and b.nu == a.nu
        if a.yield_strain() is not None:
            assert b.yield_strain() == pytest.approx(a.yield_strain())


@pytest.mark.parametrize("dx_factor", [0.5, 0.8, 2.0])
def test_a_body_resting_on_the_floor_stays_on_it_at_another_dx(dx_factor):
    base = _load(ROOT / "runs/sand2d.toml", 1e-3, 1.0)
    scene = _load(ROOT / "runs/sand2d.toml", 1e-3, dx_factor)
    floor = scene.domain.wall_cells * scene.domain.dx
    assert scene.domain.dx == pytest.approx(base.domain.dx * dx_factor)
    (body,), (base_body,) = scene.bodies, base.bodies
    assert body.lower[-1] == pytest.approx(floor)
    assert body.upper[-1] - body.lower[-1] == pytest.approx(
        base_body.upper[-1] - base_body.lower[-1]
    )


def test_the_worker_record_is_found_among_what_petsc_options_print():
    """-log_view prints after the record: the record is the marked line, the rest is kept."""
    out = (
        f'  0 SNES Function norm 1.0\n{RECORD_PREFIX}{{"K": 3.5}}\n---- PETSc Performance Summary\n'
    )
    record, rest = split_worker_output(out)
    assert record == {"K": 3.5}
    assert rest == "  0 SNES Function norm 1.0\n---- PETSc Performance Summary"
    assert split_worker_output("no record here")[0] is None


def _run(K, ratio, failure=None, fp=3.5, t_exp=1e-3):
    return {"K": K, "speed_ratio": ratio, "t_implicit": K * 1e-3, "t_explicit": t_exp,
            "dt_implicit": 1e-3, "dt_explicit": 1e-4, "fixed_point": fp,
            "failure": failure}  # fmt: skip


def test_repeated_runs_give_medians_and_the_ratio_range():
    """``--repeat``: the medians of the times, K and ratio over the runs, the ratio's range,
    and the counts of the run of median K."""
    r = summarize_runs([_run(14.0, 0.90, fp=3.4), _run(12.0, 1.05, fp=3.3), _run(13.0, 0.97)])
    assert (r["K"], r["speed_ratio"], r["t_explicit"]) == (13.0, 0.97, 1e-3)
    assert r["t_implicit"] == pytest.approx(13e-3) and r["runs"] == 3
    assert r["ratio_range"] == (0.90, 1.05)
    assert r["fixed_point"] == 3.5  # the median-K run's own
    two = summarize_runs([_run(10.0, 1.2), _run(12.0, 1.0)])
    assert two["K"] == 11.0 and two["fixed_point"] == 3.5 and two["ratio_range"] == (1.0, 1.2)
    one = summarize_runs([_run(9.0, 1.1)])
    assert (one["K"], one["ratio_range"], one["runs"]) == (9.0, (1.1, 1.1), 1)
    # the least disturbed steps, each from its own run: 10 explicit steps of 0.9 ms per 12 ms
    drift = summarize_runs([_run(12.0, 0.8, t_exp=1.0e-3), _run(14.0, 0.6, t_exp=0.9e-3)])
    assert drift["ratio_of_minima"] == pytest.approx(10 * 0.9e-3 / 12e-3)


def test_a_failed_run_is_the_repeated_cases_record():
    failed = _run(float("nan"), float("nan"), failure="step 2: SNES DIVERGED_MAX_IT")
    r = summarize_runs([_run(12.0, 1.0), failed])
    assert r["failure"] == failed["failure"] and r["runs"] == 2


def test_the_table_names_a_run_that_warned_it_is_not_faithful(monkeypatch, capsys):
    """A worker whose integrator warned (the F₀ tolerance above a yield strain) gets the
    warning printed under the table, next to its K."""
    import pnetsim.bench_implicit as bench

    record = _run(110.0, 212.0) | {
        "case": "metal2d_stiff", "steps": 1, "particles": 10, "dofs": 20, "dt_implicit": 1e-2,
        "dt_explicit": 4e-7, "fixed_point_max": 6, "newton_per_solve": 1.0,
        "ksp_per_newton": 6.5, "objective_per_newton": 2.0, "contraction": 0.67,
        "yielding": 1.0, "cutbacks": 0, "bytes_per_particle": 3e3, "rebuilds": 1,
        "implicit_cfl": 9.4e3, "matrix_free": False, "stages": {}, "solver_output": "",
        "warning": "step 1: the implicit tolerance (0.005 x 2.1 m/s) allows a strain error",
    }  # fmt: skip
    monkeypatch.setattr(bench, "_launch", lambda *args: dict(record))
    bench.run_implicit_benchmark(("metal2d_stiff",))
    out = capsys.readouterr().out
    assert "  metal2d_stiff warned: step 1: the implicit tolerance (0.005 x 2.1 m/s)" in out
    record["warning"], record["dt_implicit"] = None, 2.5e-3
    bench.run_implicit_benchmark(("metal2d_stiff",))
    out = capsys.readouterr().out
    assert "warned" not in out
    assert " 2.5e-03  4.00e-07" in out  # a set Δt as set (one digit printed 3e-03)


def test_several_rank_counts_give_a_table_each_and_the_speedups_per_round(monkeypatch, capsys):
    """``--ranks 1,2``: every round runs each case at each count, and each speedup is the
    ratio of two runs of one round (a slow minute slows both)."""
    import pnetsim.bench_implicit as bench

    base = _run(10.0, 1.0) | {
        "case": "sand3d", "steps": 1, "particles": 10, "dofs": 20, "fixed_point_max": 2,
        "newton_per_solve": 1.0, "ksp_per_newton": 2.0, "objective_per_newton": 2.0,
        "contraction": None, "yielding": None, "cutbacks": 0, "bytes_per_particle": 3e3,
        "rebuilds": 0, "implicit_cfl": 0.9, "matrix_free": True, "stages": {},
        "solver_output": "", "warning": None,
    }  # fmt: skip
    # Round 1 is slow (t × 2 at both counts), round 2 quiet: the speedups are 1.5 and 1.6.
    times = iter([(0.20, 2e-3), (0.40 / 3, 1e-3), (0.10, 1e-3), (0.0625, 0.5e-3)])

    def launch(case, ranks, *args):
        t_imp, t_exp = next(times)
        return base | {"t_implicit": t_imp, "t_explicit": t_exp}

    monkeypatch.setattr(bench, "_launch", launch)
    records = bench.run_implicit_benchmark(("sand3d",), ranks=(1, 2), repeat=2)
    out = capsys.readouterr().out
    assert [r["ranks"] for r in records] == [1, 2]
    assert "implicit vs explicit, 1 rank(s)" in out and "implicit vs explicit, 2 rank(s)" in out
    assert "sand3d at 2 ranks: implicit 1.55 [1.50, 1.60], explicit 2.00 [2.00, 2.00]" in out


def test_the_parts_benches_get_the_case_with_nn_equal_to_psi():
    """``elastic_case`` (bench/step_parts.py, bench/assembly_bench.py): the case's scene at
    its implicit Δt, every plastic material relaxed around NN = ψ, no network loaded."""
    from mpi4py import MPI

    integ, scene, n = elastic_case("snow2d", MPI.COMM_SELF)
    assert scene.integrator.dt == SCENES["snow2d"].dt and n == len(integ.particles)
    assert all(e.relaxed and e.network is None for e in integ.energies)
    integ.destroy()
    integ.grid.destroy()


@pytest.mark.parametrize("case", ["snow2d", "metal2d_stiff"])
def test_a_random_network_has_the_architecture_the_scene_ships(case):
    """``--energy random``: the architecture of the model file the scene names (snow2d's 16×2),
    the default where it names none (metal2d_stiff's condensed energy names no file)."""
    from pnetsim.config import EnergyConfig
    from pnetsim.nn import load_energy
    from pnetsim.nn.torchscript import DEFAULT_HIDDEN

    c = SCENES[case]
    scene = _load(ROOT / c.path, c.dt, c.dx_factor)
    (name,) = [n for n in scene.material_names if scene.materials[n].is_plastic]
    model, config = scene.materials[name], scene.energies.get(name, EnergyConfig())
    arch = load_energy(random_like(model, config), model).metadata["architecture"]
    shipped = load_energy(config.network, model).metadata["architecture"] if config.network else {}
    assert arch["hidden"] == shipped.get("hidden", DEFAULT_HIDDEN)
    assert arch["hidden"] == {"snow2d": 16, "metal2d_stiff": DEFAULT_HIDDEN}[case]


def _bench_script(name: str):
    return load_script(f"bench/{name}.py")


def test_the_step_timeline_counts_every_step_and_fits_both_costs(capsys):
    """bench/step_timeline.py: one row per F₀ count whose steps add up to the window, and a fit
    whenever the counts differ."""
    assert _bench_script("step_timeline").main(["--case", "snow2d_impact", "--steps", "45"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines()[2:] if line.split()[0].isdigit()]
    assert sum(int(r[1]) for r in rows) == 45
    assert len(rows) > 1 and "ms per F0 iteration" in out  # the impact starts by step 40


def test_the_network_gradient_bench_times_both_methods(capsys):
    """bench/network_gradient.py: a row per model and batch size with both timings, then a
    row per MLP batch size with the chunk size and both passes' timings, then a row per width
    and batch size with both softplus timings and their round-off difference."""
    model = str(ROOT / "models" / "snow2d.pt")
    argv = [model, "--sizes", "10,20", "--mlp-sizes", "300,9000", "--repeat", "2"]
    assert _bench_script("network_gradient").main(argv) == 0
    gradient, mlp, softplus = capsys.readouterr().out.split("\n\n")
    rows = [line.split() for line in softplus.splitlines()[3:]]
    assert [(int(r[0]), int(r[1])) for r in rows] == [(16, 300), (16, 9000), (64, 300), (64, 9000)]
    assert all(float(r[2]) > 0 and float(r[3]) > 0 and float(r[5]) < 1e-12 for r in rows)
    rows = [line.split() for line in gradient.splitlines() if "snow2d.pt" in line]
    assert [int(r[1]) for r in rows] == [10, 20]
    assert all(float(r[2]) > 0 and float(r[3]) > 0 for r in rows)
    rows = [line.split() for line in mlp.splitlines() if "snow2d.pt" in line]
    assert [int(r[1]) for r in rows] == [300, 9000] and all(r[2] == "2048" for r in rows)
    assert all(float(r[3]) > 0 and float(r[4]) > 0 for r in rows)


def test_the_fixed_point_tail_counts_iterations_of_the_monitor(capsys):
    """bench/fixed_point_tail.py: counts out of the monitor's lines, none above the total."""
    import re

    assert _bench_script("fixed_point_tail").main(["--case", "sand2d_coarse"]) == 0
    out = capsys.readouterr().out
    n = int(re.search(r"(\d+) F0 iterations", out).group(1))
    few = int(re.search(r"above the tolerance: (\d+)", out).group(1))
    very_few = int(re.search(r"DOFs above: (\d+)", out).group(1))
    assert n >= 41 and 0 <= few <= n and 0 <= very_few <= n  # at least one per step


def test_set_overrides_are_typed_and_checked():
    """--set values take their field's type; a value outside a field's choices (a quoted
    '"solve"' once ran as neither nesting), an unknown key or a non-number is refused."""
    from pnetsim.config import IntegratorConfig

    config = IntegratorConfig()
    got = _overrides(["nesting=solve", "tolerance=3e-2", "anderson_depth=2"], config)
    assert got == {"nesting": "solve", "tolerance": 3e-2, "anderson_depth": 2}
    assert isinstance(got["anderson_depth"], int)
    for bad, why in [
        ('nesting="solve"', "one of solve, newton"),
        ("nestling=solve", "not a settable"),
        ("gravity=0", "not a settable"),
        ("tolerance=tight", "not a number"),
        ("anderson_depth=2.5", "not a number"),
    ]:
        with pytest.raises(ValueError, match=why):
            _overrides([bad], config)
    check_sets(["mu_s=0.25", "criterion=velocity"])
    for bad in ("mu_s=-1", "mu_s=much"):
        with pytest.raises(ValueError, match="mu_s is a factor"):
            check_sets([bad])


def test_a_failed_worker_is_one_line_with_its_own_error_or_its_last_words():
    """The worker's "pnetsim: error: …" line when it stopped on one (every rank alike), else
    its exit status, last line and the command to rerun (a crash)."""
    own = subprocess.CompletedProcess(
        ["mpiexec", "w"], 2, "", "pnetsim: error: materials.sand.energy: no file x.pt\n"
    )
    assert worker_reason(own) == "materials.sand.energy: no file x.pt"
    crash = subprocess.CompletedProcess(
        ["mpiexec", "w"], 1, "", "Traceback\n  File x\nKeyError: 'q'\n-----\n"
    )
    assert worker_reason(crash) == "exit status 1, last line: KeyError: 'q'; rerun: mpiexec w"


def test_a_failed_explicit_bench_worker_is_one_line_too():
    """``pnetsim bench explicit``'s launcher raises the worker's last words as a PnetsimError
    (the CLI prints it on one line), not a RuntimeError carrying the whole stderr."""
    from pnetsim.bench import _launch

    crash = [
        sys.executable,
        "-c",
        "import sys; print('no such case: 9d', file=sys.stderr); sys.exit(3)",
    ]
    with pytest.raises(PnetsimError, match=r"exit status 3, last line: no such case: 9d; rerun"):
        _launch(crash)


def test_the_warm_up_on_a_copy_leaves_the_timed_particles_at_their_first_step():
    """metal2d_stiff's warm-up (and its fine grid's) runs on a copy (its first step is the
    impact, which the timed steps must include): the particles the timed integrator gets are
    untouched, and the copy did step (a falling block moved)."""
    import numpy as np
    from conftest import scene_dict
    from mpi4py import MPI

    from pnetsim.boundary import Walls
    from pnetsim.config import scene_from_dict
    from pnetsim.sampling import sample_particles
    from pnetsim.simulation import grid_for_scene

    stiff = ("metal2d_stiff", "metal2d_stiff_fine")
    assert all(SCENES[k].warm_up_on_copy for k in stiff)
    assert not any(c.warm_up_on_copy for k, c in SCENES.items() if k not in stiff)
    data = scene_dict(2, integrator={"type": "implicit", "dt": 1e-3})
    data["bodies"][0]["velocity"] = [0.0, -1.0]
    scene = scene_from_dict(data)
    grid = grid_for_scene(scene, MPI.COMM_SELF)
    particles, _ = sample_particles(scene, grid)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    x, v = particles.x.copy(), particles.v.copy()
    stepped = warm_up_on_copy(scene, grid, particles, walls, 1e-3)
    assert np.array_equal(particles.x, x) and np.array_equal(particles.v, v)
    assert np.abs(stepped.x - x).max() > 1e-4  # 1 m/s for 1 ms
    grid.destroy()


def test_a_set_time_step_is_the_one_the_timed_implicit_steps_take():
    """``--set dt=`` replaces the case's Δt in the steps the worker times, not only in the
    scene the integrator reads (it once set the scene's and stepped the case's)."""
    cmd = [sys.executable, "-m", "pnetsim.bench_implicit", "--worker", "sand2d_coarse"]
    cmd += ["--steps", "1", "--energy", "elastic", "--set", "dt=5e-4"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    record, _ = split_worker_output(done.stdout)
    assert record["dt_implicit"] == 5e-4
    assert record["speed_ratio"] == pytest.approx(
        (record["t_explicit"] / record["dt_explicit"]) / (record["t_implicit"] / 5e-4)
    )
