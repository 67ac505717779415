"""runs/validation/body_motion.py: a falling block's mean velocity and lowest point per frame."""

import numpy as np
import pytest
from conftest import load_script, scene_dict
from mpi4py import MPI

from pnetsim.config import scene_from_dict
from pnetsim.simulation import Simulation


def _script():
    return load_script("runs/validation/body_motion.py")


def test_a_falling_block_speeds_up_and_drops(tmp_path):
    data = scene_dict(2, integrator={"dt": 1e-4, "gravity": [0.0, -10.0]}, time={"end": 0.02},
                      output={"interval": 0.01})  # fmt: skip
    Simulation(scene_from_dict(data), tmp_path / "run", MPI.COMM_SELF, progress="none").run()
    rows = _script().motion(tmp_path / "run", "soft")
    times = [t for t, *_ in rows]
    assert times == pytest.approx([0.0, 0.01, 0.02])
    vy = np.array([v[1] for _, v, _, _ in rows])
    np.testing.assert_allclose(vy, -10.0 * np.array(times), atol=1e-6)  # free fall
    lows = [lo for *_, lo, _ in rows]
    assert lows[0] > lows[1] > lows[2]
    with pytest.raises(SystemExit, match="no material 'ball'; materials are soft"):
        _script().motion(tmp_path / "run", "ball")
