"""Training: samples cover the box, the loss goes down, the result is a valid model file."""

import numpy as np
import pytest
import torch
from conftest import load_script

from pnetsim.constitutive import DruckerPrager, StVKHencky
from pnetsim.nn import load_energy
from pnetsim.nn.ranges import TrainingRanges, default_ranges, principal_log_stretches
from pnetsim.nn.torchscript import make_metadata, save_energy
from pnetsim.nn.training import TrainConfig, sample, train


def sand(dim=2):
    return DruckerPrager(E=3.537e5, nu=0.3, rho=2200.0, dim=dim, friction_angle=35.0, name="sand")


def test_samples_lie_in_the_ranges_and_targets_are_the_library_stress():
    m = sand(3)
    r = default_ranges(m)
    data = sample(m, r, 500, np.random.default_rng(0), tangent=True)
    logs = principal_log_stretches(data.F0)
    assert logs.min() >= r.log_stretch[0] - 1e-12 and logs.max() <= r.log_stretch[1] + 1e-12
    # F stays within the box (stretch) and the relative rotations around F0
    rel = np.linalg.norm(data.F - data.F0, axis=(1, 2))
    assert rel.max() < 4 * r.box
    np.testing.assert_allclose(data.G, m.target_stress(data.F, data.h))
    assert data.W is not None and np.all(np.isfinite(data.DGW))


def test_a_tiny_training_run_reduces_the_loss_and_saves_a_valid_model(tmp_path):
    m = StVKHencky(E=1e5, nu=0.3, rho=1000.0, dim=2)
    r = TrainingRanges((-0.1, 0.05), 0.1)
    cfg = TrainConfig(hidden=16, layers=2, samples=3000, epochs=6, batch=128, lr=1e-2, tangent=0.1)
    result = train(m, r, cfg)
    h = result.history
    assert h["val"][-1] < 0.1 * h["initial_val"][0], (h["initial_val"], h["val"])
    assert result.report["heldout"]["median"] < 0.3, result.report["heldout"]
    again = train(m, r, cfg)  # reproducible with the seed
    assert again.history["val"] == h["val"]
    path = save_energy(result.net, tmp_path / "tiny.pt", make_metadata(m, result.net, r, {}))
    model = load_energy(path, m)
    F = np.broadcast_to(np.eye(2), (3, 2, 2)) * 0.98
    _, P = model.gradient(F, F, np.zeros((3, 2)))
    Ft = torch.from_numpy(np.ascontiguousarray(F)).requires_grad_(True)
    ref = result.net(
        Ft, torch.from_numpy(np.ascontiguousarray(F)), torch.zeros(3, 2, dtype=torch.float64)
    )
    (Pref,) = torch.autograd.grad(ref.sum(), Ft)
    np.testing.assert_allclose(P, Pref.numpy(), rtol=1e-12)


def test_ranges_from_a_run_use_the_material_s_recorded_F_and_state(tmp_path):
    import h5py

    from pnetsim.constitutive import CamClay
    from pnetsim.nn.ranges import ranges_from_run

    snow = CamClay(E=1.4e5, nu=0.2, rho=400.0, dim=2, friction_angle=45.0, beta=0.3, xi=1.0)
    rng = np.random.default_rng(0)
    path = tmp_path / "particles.h5"
    with h5py.File(path, "w") as f:
        for k in range(3):
            g = f.create_group(f"frame_{k:06d}")
            n = 400
            logs = rng.uniform(-0.2, 0.05, (n, 2))
            g["F"] = np.exp(logs)[:, None, :] * np.eye(2)
            g["material"] = np.where(np.arange(n) < 300, 1, 0).astype(np.int32)
            g["log_jp"] = np.where(np.arange(n) < 300, rng.uniform(-0.6, 0.1, n), 5.0)
            g["plastic_strain"] = np.zeros(n)
    r = ranges_from_run(path, snow, 1, box=0.2)
    lo, hi = r.log_stretch
    assert -0.2 <= lo < -0.19 and 0.04 < hi <= 0.05
    a, b = r.hardening["log_jp"]
    assert -0.6 <= a < -0.58 and 0.08 < b <= 0.1  # material 0's log_jp = 5 is not counted
    assert r.box == 0.2


@pytest.mark.parametrize("dim", [2, 3])
def test_principal_log_stretches_are_the_logs_of_the_singular_values(dim):
    """Reflections included (the compiled SVD signs the last value; the stretches are |σ|)."""
    rng = np.random.default_rng(4)
    F = np.eye(dim) + 0.3 * rng.standard_normal((200, dim, dim))
    F[::3, 0] *= -1.0  # det F < 0
    F[1] = np.diag([2.0] + [1e-9] * (dim - 1))  # floored at 1e-6
    expected = np.log(np.maximum(np.linalg.svd(F, compute_uv=False), 1e-6))
    np.testing.assert_allclose(np.sort(principal_log_stretches(F), 1), np.sort(expected, 1),
                               rtol=0, atol=1e-12)  # fmt: skip


def _exit_of(name: str, argv: list[str], capsys, monkeypatch) -> tuple[int, str]:
    """Run ``train/NAME.py``'s ``main(argv)`` from the repository root, expecting it to exit:
    (its exit code, its stderr)."""
    from pathlib import Path

    module = load_script(f"train/{name}.py")
    monkeypatch.chdir(Path(__file__).resolve().parents[2])
    with pytest.raises(SystemExit) as info:
        module.main(argv)
    return info.value.code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scene", "runs/nonexist.toml"], "runs/nonexist.toml: No such file or directory"),
        (["--material", "foo"], "runs/sand2d.toml: no [materials.foo]; it has sand"),
        (["--scene", "README.md"], "README.md: not a TOML scene file"),
        (
            ["--set", "nu=0.7"],
            "sand2d.toml: materials.sand.nu: Poisson's ratio must be in (-1, 0.5)",
        ),
        (["--set", "nu=abc"], "--set nu=abc: VALUE must be a TOML value"),
        (["--epochs", "0"], "argument --epochs: must be in [1, ∞), got 0"),
        (["--holdout", "1.5"], "argument --holdout: must be in (0, 1), got 1.5"),
        (["--samples", "3"], "argument --samples: must be in [100, ∞)"),
        (["--log-stretch-range", "0.1", "-0.1"], "--log-stretch-range: LO < HI"),
        (["--range-from", "README.md"], "--range-from README.md: not a run's particles.h5"),
    ],
)
def test_the_training_script_refuses_bad_inputs_before_training(
    tmp_path, capsys, monkeypatch, args, message
):
    """Each bad input stops the script with argparse's exit code 2 and one line naming it, and
    no model file is written (so nothing is trained for nothing)."""
    base = {"--scene": "runs/sand2d.toml", "--material": "sand", "--out": str(tmp_path / "m.pt")}
    argv = [x for key, value in base.items() if key not in args for x in (key, value)] + args
    code, err = _exit_of("plasticitynet", argv, capsys, monkeypatch)
    assert code == 2
    assert message in err and "Traceback" not in err, err
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["nonexist.pt"], "nonexist.pt: energy model file does not exist"),
        (["README.md"], "README.md: not a TorchScript model file"),
        (["models/sand2d.pt", "--samples", "100", "--run", "README.md"], "--run README.md: not"),
    ],
)
def test_the_accuracy_report_names_a_bad_model_or_run_file(capsys, monkeypatch, args, message):
    code, err = _exit_of("accuracy", args, capsys, monkeypatch)
    assert code == 2 and message in err and "Traceback" not in err, err
