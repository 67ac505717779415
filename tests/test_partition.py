"""Subdomains: the axes the DMDA may split, and cuts that share the particles out evenly."""

import numpy as np
import pytest
from conftest import assert_all_ranks, gather_by_id, petsc_options, scene_dict
from mpi4py import MPI
from petsc4py import PETSc

from pnetsim.config import scene_from_dict
from pnetsim.errors import OptionsError
from pnetsim.io import read_frame
from pnetsim.partition import (
    balance,
    balanced_counts,
    partition_choice,
    process_grid,
    rebalance_threshold,
)
from pnetsim.sampling import sample_particles
from pnetsim.simulation import Simulation, grid_for_scene

D = PETSc.DECIDE


def test_uniform_cost_gives_slabs_of_equal_width():
    assert balanced_counts(np.ones(40), 4).tolist() == [10, 10, 10, 10]
    assert balanced_counts(np.ones(41), 2).tolist() in ([20, 21], [21, 20])


def test_a_body_off_centre_gets_the_cut_through_its_median():
    cost = np.full(64, 0.01)
    cost[5:15] += 100.0  # a body over nodes 5 … 14
    assert balanced_counts(cost, 2).tolist() == [10, 54]


def test_slabs_keep_the_stencil_width_and_cover_the_axis():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n, parts = int(rng.integers(8, 60)), int(rng.integers(1, 5))
        cost = rng.exponential(size=n) * (rng.uniform(size=n) < 0.3)
        counts = balanced_counts(cost, parts)
        assert len(counts) == parts and counts.sum() == n and counts.min() >= 2, (cost, counts)
    # Everything on the first node: the later slabs are as narrow as the DMDA allows.
    cost = np.zeros(20)
    cost[0] = 1.0
    assert balanced_counts(cost, 3).tolist() == [2, 2, 16]
    with pytest.raises(ValueError, match="3 slabs of at least 2 nodes do not fit in 5"):
        balanced_counts(np.ones(5), 3)


def _thrown(velocity, dim=3, end=0.3):
    body = {"shape": "sphere", "material": "soft", "center": [0.3, 0.5, 0.3][:dim]}
    body.update(radius=0.1, velocity=velocity)
    return scene_from_dict(scene_dict(dim, bodies=[body], time={"end": end}))


def test_process_grid_keeps_gravity_and_the_bodies_travel_whole():
    """Gravity is along the last axis; the box is 1 m, the run 0.3 s."""
    thrown = _thrown([2.0, 0.0, -3.0])
    assert process_grid(thrown, 2) == [1, D, 1]  # x: travels 0.6 of the box
    assert process_grid(thrown, 1) == [D, D, 1]
    assert process_grid(_thrown([0.0, 0.0, 0.0]), 2) == [D, D, 1]
    assert process_grid(_thrown([0.2, 0.0, 0.0]), 2) == [D, D, 1]  # 0.06 of the box: stays
    assert process_grid(_thrown([2.0, 1.5, 0.0]), 2) == [D, D, 1]  # not twice as far as y
    assert process_grid(_thrown([0.0, -2.0, 0.0]), 2) == [D, 1, 1]
    # y has 33 nodes: room for 16 slabs of 2, not 17.
    assert process_grid(_thrown([2.0, 0.0, 0.0]), 16) == [1, D, 1]
    assert process_grid(_thrown([2.0, 0.0, 0.0]), 17) == [D, D, 1]
    assert process_grid(_thrown([2.0, 0.0], dim=2), 2) == [D, 1]


def test_an_unknown_partition_is_refused():
    with petsc_options(pnetsim_partition="rcb"):
        with pytest.raises(OptionsError, match="-pnetsim_partition: must be one of particles"):
            partition_choice()


def _off_centre_body(dim):
    """A box in the low corner whose halves and quarters along x and y end between nodes
    (at (k + ½) Δx, where the owner of a particle changes), so 2 and 4 ranks can share it
    out exactly."""
    body = {"shape": "box", "material": "soft"}
    return body | {"lower": [3.5 / 32] * dim, "upper": [11.5 / 32, 15.5 / 32, 13.5 / 32][:dim]}


def _off_centre(dim):
    return scene_from_dict(scene_dict(dim, bodies=[_off_centre_body(dim)]))


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [2, 3])
def test_balance_shares_the_particles_out_and_keeps_every_one_once(dim):
    comm = MPI.COMM_WORLD
    scene = _off_centre(dim)
    grid = grid_for_scene(scene, comm)
    uniform = grid.ownership_ranges
    particles, n_total = sample_particles(scene, grid)
    grid, particles = balance(grid, particles)
    counts = comm.allgather(len(particles))
    everyone = gather_by_id(particles)
    assert_all_ranks(np.array_equal(everyone["id"], np.arange(n_total)), "every id once")
    assert_all_ranks(bool(grid.owns(particles.x).all()), "every particle on its owner")
    ranges = comm.allgather(grid.ownership_ranges)
    assert_all_ranks(all(r == ranges[0] for r in ranges), f"one decomposition: {ranges}")
    if comm.size > 1:
        # The body fills the low corner: PETSc's even cuts give rank 0 all of it.
        assert_all_ranks(grid.ownership_ranges != uniform, f"cuts moved from {uniform}")
        assert_all_ranks(max(counts) <= 1.02 * n_total / comm.size, f"balanced: {counts}")
    grid.destroy()


@pytest.mark.mpi
def test_uniform_partition_keeps_petscs_cuts():
    comm = MPI.COMM_WORLD
    scene = _off_centre(2)
    with petsc_options(pnetsim_partition="uniform"):
        grid = grid_for_scene(scene, comm)
        uniform = grid.ownership_ranges
        particles, _ = sample_particles(scene, grid)
        kept, _ = balance(grid, particles)
        assert_all_ranks(kept is grid and kept.ownership_ranges == uniform, "PETSc's cuts")
    grid.destroy()


@pytest.mark.mpi
def test_a_run_and_its_restart_start_from_balanced_cuts(shared_dir):
    """The run cuts at its sampled particles' quantiles and a restart at the checkpoint's;
    both keep the process grid the command line asks for."""
    comm = MPI.COMM_WORLD
    scene = _off_centre(2)
    options = {"da_processors_x": str(comm.size), "da_processors_y": "1"}
    with petsc_options(**options):
        sim = Simulation(scene, shared_dir / "run", comm, progress="none")
        assert_all_ranks(sim.grid.proc_sizes == (comm.size, 1), f"{sim.grid.proc_sizes}")
        sim.run(max_steps=4)  # ends with a checkpoint
        sim.close()
        again = Simulation(scene, shared_dir / "run", comm, restart=True, progress="none")
        assert_all_ranks(again.grid.proc_sizes == (comm.size, 1), f"{again.grid.proc_sizes}")
        counts = comm.allgather(len(again.particles))
        assert_all_ranks(max(counts) <= 1.1 * again.n_total / comm.size, f"balanced: {counts}")
        again.close()


@pytest.mark.mpi
@pytest.mark.parametrize("integrator", ["explicit", "implicit"])
def test_a_run_on_moved_cuts_matches_the_run_on_one_rank(shared_dir, integrator):
    """The cuts change where particles are summed, not what a run computes."""
    comm = MPI.COMM_WORLD
    data = scene_dict(
        2,
        bodies=[_off_centre_body(2) | {"velocity": [0.5, -0.5]}],
        integrator={"type": integrator, "dt": 1e-4 if integrator == "explicit" else 1e-3},
        time={"end": 2e-3 if integrator == "explicit" else 6e-3},
        output={"interval": 1.0},
    )
    scene = scene_from_dict(data)
    serial = Simulation(scene, shared_dir / f"one-{comm.rank}", MPI.COMM_SELF, progress="none")
    serial.run()
    serial.close()
    sim = Simulation(scene, shared_dir / "all", comm, progress="none")
    moved = sim.grid.ownership_ranges
    assert_all_ranks(len(sim.particles) > 0, f"particles on every rank (cuts {moved})")
    sim.run()
    sim.close()
    a = read_frame(shared_dir / f"one-{comm.rank}" / "particles.h5")
    b = read_frame(shared_dir / "all" / "particles.h5")
    assert_all_ranks(a["step"] == b["step"] > 0, f"steps {a['step']} {b['step']}")
    for key in ("x", "v", "F"):
        err = np.abs(a[key] - b[key]).max() / np.abs(a[key]).max()
        assert_all_ranks(err < 1e-9, f"{key}: relative difference {err} on cuts {moved}")


def test_a_rebalance_threshold_below_one_is_refused():
    for value in ("0.5", "abc"):
        with petsc_options(pnetsim_rebalance=value):
            with pytest.raises(OptionsError, match=r"-pnetsim_rebalance: must be 0 .* got"):
                rebalance_threshold()
    with petsc_options(pnetsim_rebalance="1.5"):
        assert rebalance_threshold() == 1.5
    with petsc_options(pnetsim_rebalance="1.5", pnetsim_partition="uniform"):
        assert rebalance_threshold() == 0.0


def _thrown_sideways(integrator):
    """The off-centre box thrown along x, the cut axis: it crosses the first cut within a
    frame or two."""
    explicit = integrator == "explicit"
    return scene_dict(
        2,
        bodies=[_off_centre_body(2) | {"velocity": [4.0, 0.0]}],
        integrator={"type": integrator, "dt": 1e-4 if explicit else 1e-3},
        time={"end": 0.05 if explicit else 0.03},
        output={"interval": 0.01 if explicit else 0.005},
    )


@pytest.mark.mpi
@pytest.mark.parametrize("integrator", ["explicit", "implicit"])
def test_frames_re_cut_the_grid_behind_a_travelling_body_and_the_run_stays_the_same(
    shared_dir, integrator, capsys
):
    comm = MPI.COMM_WORLD
    scene = scene_from_dict(_thrown_sideways(integrator))
    serial = Simulation(scene, shared_dir / f"one-{comm.rank}", MPI.COMM_SELF, progress="none")
    serial.run()
    serial.close()
    cuts = {}
    for threshold in ("1.2", "0"):
        with petsc_options(pnetsim_rebalance=threshold):
            sim = Simulation(scene, shared_dir / threshold, comm, progress="log")
            first = sim.grid.ownership_ranges
            sim.run()
            said = "re-cut: busiest rank" in capsys.readouterr().out  # rank 0 prints
            expected = threshold != "0" and comm.size > 1
            assert_all_ranks(comm.rank != 0 or said == expected, f"a frame line said so: {said}")
            cuts[threshold] = (first, sim.grid.ownership_ranges)
            steps = sim.step
            assert_all_ranks(sim.integrator.step_index == steps, "the step count carried")
            if integrator == "implicit":
                counted = sim.integrator.stats["steps"]
                assert_all_ranks(counted == steps, f"{counted} of {steps} steps counted")
            sim.close()
        a = read_frame(shared_dir / f"one-{comm.rank}" / "particles.h5")
        b = read_frame(shared_dir / threshold / "particles.h5")
        assert_all_ranks(np.array_equal(a["id"], b["id"]), "every particle once")
        for key in ("x", "v", "F"):
            err = np.abs(a[key] - b[key]).max() / np.abs(a[key]).max()
            assert_all_ranks(err < 1e-9, f"-pnetsim_rebalance {threshold}: {key} differs by {err}")
    first, last = cuts["0"]
    assert_all_ranks(first == last, f"never re-cut: {first} -> {last}")
    first, last = cuts["1.2"]
    assert_all_ranks(comm.size == 1 or first != last, f"re-cut behind the body: {first} -> {last}")
