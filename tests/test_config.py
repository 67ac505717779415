"""Scene validation: every bad input is refused with its key named."""

import copy

import pytest
from conftest import scene_dict

from pnetsim.config import load_scene, scene_from_dict
from pnetsim.errors import SceneError


def test_valid_scene_builds_typed_config():
    scene = scene_from_dict(scene_dict(3))
    assert scene.dim == 3 and scene.domain.cells == (32, 32, 32)
    assert scene.boundary["z_max"] == "slip"
    assert scene.integrator.gravity == (0.0, 0.0, -9.81)
    assert scene.particles.per_axis(3) == 2


def _with(path: str, value, dim: int = 2) -> dict:
    data = copy.deepcopy(scene_dict(dim))
    node = data
    *parents, last = path.split(".")
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "key", "message"),
    [
        ("domain.size", [1.0], "domain.size", "expected 2 or 3 numbers"),
        ("domain.dx", -0.1, "domain.dx", "must be > 0"),
        ("domain.dx", 0.3, "domain.dx", "not a whole number of cells"),
        ("domain.dx", "fine", "domain.dx", "expected a number"),
        ("domain.colour", "red", "domain.colour", "unknown key"),
        ("boundary.y_min", "glue", "boundary.y_min", "must be one of sticky, slip, separate"),
        ("particles.per_cell", 3, "particles.per_cell", "must be k^2"),
        ("particles.jitter", 0.7, "particles.jitter", "must be in [0, 0.5)"),
        ("bodies.0.material", "steel", "bodies[0].material", "unknown material 'steel'"),
        ("bodies.0.upper", [1.2, 0.6], "bodies[0]", "outside the interior"),
        ("bodies.0.upper", [0.2, 0.6], "bodies[0].upper", "must exceed lower"),
        ("bodies.0.shape", "torus", "bodies[0].shape", "must be one of box, sphere"),
        ("bodies.0.velocity", [1.0], "bodies[0].velocity", "expected 2 numbers"),
        ("integrator.dt", KeyError, "integrator.dt", "required key is missing"),
        ("integrator.dt", True, "integrator.dt", "expected a number"),
        ("integrator.type", "rk4", "integrator.type", "must be one of explicit, implicit"),
        ("integrator.cfl", 2.0, "integrator.cfl", "must be ≤ 1"),
        ("integrator.criterion", "energy", "integrator.criterion", "must be one of velocity"),
        ("integrator.initial_guess", "zero", "integrator.initial_guess", "must be one of previous"),
        ("time.end", 0.0, "time.end", "must be > 0"),
        ("output.checkpoint_every", 0, "output.checkpoint_every", "must be ≥ 1"),
        ("materials.soft.nu", 0.5, "materials.soft.nu", ""),
        ("materials.soft.E", -1.0, "materials.soft.E", ""),
        ("materials.soft.stiffness", 1.0, "materials.soft.stiffness", ""),
        ("extra", 1, "extra", "unknown key"),
    ],
)
def test_bad_values_name_their_key(path, value, key, message):
    with pytest.raises(SceneError) as info:
        scene_from_dict(_with(path, value))
    assert info.value.key == key
    assert message in info.value.problem
    assert str(info.value).startswith(f"{key}: ")


def test_load_scene_reports_toml_errors_and_applies_overrides(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[domain\nsize = 1")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path / "missing.toml")
    scene = load_scene("runs/elastic2d.toml", dt=2e-5, end_time=0.5, integrator="implicit")
    assert (scene.integrator.dt, scene.end_time, scene.integrator.type) == (2e-5, 0.5, "implicit")
    with pytest.raises(SceneError, match="--dt: must be > 0"):
        load_scene("runs/elastic2d.toml", dt=-1.0)


def test_shipped_scenes_are_valid():
    from pathlib import Path

    for path in sorted(Path("runs").glob("*.toml")):
        load_scene(path)
