"""The shipped scenes in runs/: they validate, run a few steps, and show their material."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

from pnetsim.config import load_scene, scene_from_dict
from pnetsim.simulation import Simulation

RUNS = Path(__file__).resolve().parents[1] / "runs"
SCENES = ("sand2d", "snow2d", "metal2d", "metal2d_stiff", "sand3d", "snow3d", "metal3d")
EXPLICIT = tuple(s for s in SCENES if s != "metal2d_stiff")


def _run(scene, tmp_path: Path, steps: int):
    sim = Simulation(scene, tmp_path, comm=MPI.COMM_SELF)
    try:
        sim.run(max_steps=steps)
        p = sim.particles
        return p.x.copy(), p.v.copy(), p.F.copy(), p.state.copy()
    finally:
        sim.close()


@pytest.mark.parametrize("name", SCENES)
def test_scene_validates(name):
    scene = load_scene(RUNS / f"{name}.toml")
    assert scene.dim == (3 if name.endswith("3d") else 2)
    assert any(m.is_plastic for m in scene.materials.values())


@pytest.mark.parametrize("name", EXPLICIT)
def test_scene_runs_a_few_steps(name, tmp_path):
    scene = load_scene(RUNS / f"{name}.toml")
    x, v, F, state = _run(scene, tmp_path, steps=2)
    for a in (x, v, F, state):
        assert np.all(np.isfinite(a))
    assert (tmp_path / "particles.h5").exists()


def test_stiff_metal_runs_as_written(tmp_path):
    """E = 1e10 at dt = 1e-2: 23 000 times the explicit limit, one implicit step converges."""
    scene = load_scene(RUNS / "metal2d_stiff.toml")
    assert scene.integrator.type == "implicit"
    assert load_scene(RUNS / "metal2d_stiff.toml", integrator="explicit").stable_dt() < 1e-6
    x, v, F, state = _run(scene, tmp_path, steps=1)
    for a in (x, v, F, state):
        assert np.all(np.isfinite(a))


def _small(name: str, dx: float, end: float) -> dict:
    """A shipped scene on a coarser grid, explicit at its CFL limit."""
    data = tomllib.loads((RUNS / f"{name}.toml").read_text())
    data["domain"]["dx"] = dx
    data["particles"].pop("jitter", None)
    data["time"]["end"] = end
    data["integrator"]["type"] = "explicit"
    return data


def _at_stable_dt(data: dict):
    data["integrator"]["dt"] = 1.0  # placeholder, replaced below
    data["integrator"]["on_cfl_violation"] = "substep"
    scene = scene_from_dict(data)
    data["integrator"]["dt"] = 0.99 * scene.stable_dt()
    data["integrator"].pop("on_cfl_violation")
    return scene_from_dict(data)


def test_sand_column_spreads_plastically(tmp_path):
    """A sand column (coarse grid) slumps: it widens, and it does so by plastic flow; an
    elastic column of the same stiffness would only sag by ~rho g H / E ~ 1e-2 strain."""
    data = _small("sand2d", dx=1.5 / 48, end=1.0)
    h = 1.5 / 48
    data["bodies"][0]["lower"] = [0.6, 3 * h]
    data["bodies"][0]["upper"] = [0.9, 3 * h + 0.3]
    scene = _at_stable_dt(data)
    sim = Simulation(scene, tmp_path, comm=MPI.COMM_SELF)
    try:
        x0 = sim.particles.x.copy()
        sim.run(max_steps=round(0.3 / scene.integrator.dt))
        x, state = sim.particles.x, sim.particles.state
    finally:
        sim.close()
    width0 = np.ptp(x0[:, 0])
    assert np.ptp(x[:, 0]) > 1.5 * width0
    assert np.max(x[:, 1]) < 0.8 * np.max(x0[:, 1])
    assert np.mean(state[:, 1] > 1e-3) > 0.5  # plastic_strain


def test_snowball_compacts(tmp_path):
    """Cam-Clay hardening: the snowball's log J_p drops below its initial value on impact."""
    data = _small("snow2d", dx=1.0 / 64, end=0.1)
    scene = _at_stable_dt(data)
    x, _, _, state = _run(scene, tmp_path, steps=round(0.06 / scene.integrator.dt))
    assert np.all(np.isfinite(x))
    assert np.min(state[:, 0]) < -0.05 - 0.02  # log_jp below initial_log_jp = -0.05


def test_metal_bar_yields_under_impact(tmp_path):
    """von Mises: the struck bar accumulates plastic strain (an elastic bar would not)."""
    data = _small("metal2d", dx=1.0 / 128, end=0.1)
    data["domain"]["wall_cells"] = 1  # the supports stand 3 fine cells above y = 0
    scene = _at_stable_dt(data)
    sim = Simulation(scene, tmp_path, comm=MPI.COMM_SELF)
    try:
        sim.run(max_steps=round(0.05 / scene.integrator.dt))
        names = list(scene.material_names)
        metal = sim.particles.material == names.index("metal")
        q = sim.particles.state[:, 1]
        assert np.isfinite(q).all()
        assert np.max(q[metal]) > 1e-2
        assert np.max(q[~metal]) == 0.0  # ball and supports are elastic
    finally:
        sim.close()


#: Each shipped plastic scene's PlasticityNet model (``energy`` of its plastic material).
MODELS = {
    "sand2d": "sand2d.pt",
    "snow2d": "snow2d.pt",
    "metal2d": "metal2d_e7.pt",
    "sand3d": "sand3d.pt",
    "snow3d": "snow3d.pt",
    "metal3d": "metal3d.pt",
    "sand2d_implicit": "sand2d.pt",
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_scene_points_at_its_shipped_model(name):
    """The plastic material's energy is the shipped model, and its metadata matches."""
    from pnetsim.nn import load_energy

    scene = load_scene(RUNS / f"{name}.toml")
    plastic = [m for m, model in scene.materials.items() if model.is_plastic]
    assert len(plastic) == 1
    network = scene.energies[plastic[0]].network
    assert network is not None and network.resolve() == (RUNS.parent / "models" / MODELS[name])
    load_energy(network, scene.materials[plastic[0]])  # raises ModelContractError otherwise


def test_make_run_scene_is_the_sand_column():
    """runs/sand2d_implicit.toml (make run) is runs/sand2d.toml but for how it is integrated."""
    a = tomllib.loads((RUNS / "sand2d.toml").read_text())
    b = tomllib.loads((RUNS / "sand2d_implicit.toml").read_text())
    for key in ("integrator", "time", "title"):
        a.pop(key), b.pop(key)
    assert a == b
    scene = load_scene(RUNS / "sand2d_implicit.toml")
    assert scene.integrator.type == "implicit" and scene.integrator.dt == 1e-3
