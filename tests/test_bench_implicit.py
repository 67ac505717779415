"""The implicit benchmark's scene cases: each builds, and a changed Δx keeps bodies on the floor."""

import pytest

from pnetsim.bench_implicit import ROOT, SCENES, _load


@pytest.mark.parametrize("case", sorted(SCENES))
def test_every_case_builds_its_scene(case):
    path, dt, n_implicit, n_explicit, dx_factor = SCENES[case]
    scene = _load(ROOT / path, dt, dx_factor)
    assert scene.integrator.type == "implicit" and scene.integrator.dt == dt
    assert n_implicit > 0 and n_explicit > 0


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
