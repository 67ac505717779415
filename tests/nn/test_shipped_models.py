"""Every shipped model in models/ loads against the scene material it was trained for."""

from pathlib import Path

import numpy as np
import pytest

from pnetsim.nn import load_energy
from pnetsim.nn.return_mapping import load_return_mapping
from pnetsim.nn.training import scene_material

ROOT = Path(__file__).resolve().parents[2]
NH = {"elasticity": "neo_hookean"}
#: model file -> (scene, material, table overrides, return-mapping file)
SHIPPED = {
    "sand2d.pt": ("runs/sand2d.toml", "sand", None, None),
    "sand2d_tangent.pt": ("runs/sand2d.toml", "sand", None, None),
    "sand2d_box001.pt": ("runs/sand2d.toml", "sand", None, None),
    "snow2d.pt": ("runs/snow2d.toml", "snow", None, None),
    "metal2d.pt": ("runs/metal2d_stiff.toml", "metal", None, None),
    "metal2d_32.pt": ("runs/metal2d_stiff.toml", "metal", None, None),
    "metal2d_e7.pt": ("runs/metal2d.toml", "metal", None, None),
    "sand3d.pt": ("runs/sand3d.toml", "sand", None, None),
    "snow3d.pt": ("runs/snow3d.toml", "snow", None, None),
    "metal3d.pt": ("runs/metal3d.toml", "metal", None, None),
    "metal2d_nh.pt": ("runs/metal2d_stiff.toml", "metal", NH, "metal2d_nh_return.pt"),
}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model_meets_its_contract(name):
    scene, material, overrides, rm = SHIPPED[name]
    kw = {"delta_gamma": str(ROOT / "models" / rm)} if rm else {}
    m, _ = scene_material(ROOT / scene, material, overrides, **kw)
    model = load_energy(ROOT / "models" / name, m)
    assert model.scale == 1.0
    acc = model.metadata["accuracy"]
    assert acc["samples"] > 0 and np.isfinite(acc["median"])
    assert (ROOT / "models" / name).with_suffix(".json").is_file()
    F0 = np.broadcast_to(np.eye(m.dim), (4, m.dim, m.dim)).copy()
    psi, P = model.gradient(F0 * 0.99, F0, m.initial_state(4))
    assert np.all(np.isfinite(psi)) and np.all(np.isfinite(P))
    assert model.frame_agrees()  # the implicit solver takes F₀'s frame from the compiled SVD


@pytest.mark.parametrize(
    "name,scene",
    [
        ("metal2d_nh_return.pt", "runs/metal2d_stiff.toml"),
        ("metal3d_nh_return.pt", "runs/metal3d.toml"),
    ],
)
def test_shipped_return_mappings_load(name, scene):
    m, _ = scene_material(ROOT / scene, "metal", NH)
    rm = load_return_mapping(ROOT / "models" / name, m)
    assert rm.metadata["accuracy"]["meets_target"]
