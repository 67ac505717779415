"""Model files: the metadata contract, E rescaling, derivatives and range checks."""

import json

import numpy as np
import pytest
import torch

from pnetsim.constitutive import CamClay, DruckerPrager, NeoHookean, VonMises
from pnetsim.nn import ModelContractError, load_energy, random_energy, save_energy
from pnetsim.nn.contract import METADATA_FILE
from pnetsim.nn.derivatives import (
    SOFTPLUS_FLOOR,
    _act1,
    chunk_rows,
    mlp_input_gradient,
    mlp_input_hessian,
    network_parts,
)
from pnetsim.nn.ranges import TrainingRanges
from pnetsim.nn.torchscript import make_metadata
from pnetsim.nn.training import random_rotations

pytestmark = pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")


def sand(dim=2, **kw):
    p = {"E": 3.537e5, "nu": 0.3, "rho": 2200.0, "dim": dim, "friction_angle": 35.0} | kw
    return DruckerPrager(**p, name="sand")


def snow(dim=2, **kw):
    p = dict(E=1.4e5, nu=0.2, rho=400.0, dim=dim, friction_angle=45.0, beta=0.3, xi=1.0) | kw
    return CamClay(**p, initial_log_jp=-0.05, name="snow")


def metal(dim=2, E=1e10, sy=8e4):
    return VonMises(E=E, nu=0.3, rho=1000.0, dim=dim, yield_stress=sy, name="metal")


def batch(dim, n, rng, spread=0.1):
    F0 = random_rotations(rng, n, dim) @ (np.eye(dim) + spread * rng.normal(size=(n, dim, dim)))
    F = F0 + 0.03 * rng.normal(size=(n, dim, dim))
    return F, F0, rng.uniform(-0.5, 0.2, size=(n, 2))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    return {
        (m.name, m.dim): random_energy(m, d / f"{m.name}{m.dim}d.pt")
        for m in (sand(2), sand(3), snow(2), snow(3), metal(2))
    }


def one_line_error(path, material, *needles):
    with pytest.raises(ModelContractError) as err:
        load_energy(path, material)
    msg = str(err.value)
    assert "\n" not in msg, msg
    for needle in needles:
        assert needle in msg, msg
    return msg


def test_mismatches_are_one_line_errors_naming_key_and_values(files, tmp_path):
    path = files[("sand", 2)]
    one_line_error(path, snow(2), "material.elasticity", "stvk_hencky", "neo_hookean_borden")
    one_line_error(path, sand(3), "'dim'", "2", "3")
    one_line_error(path, sand(2, nu=0.25), "material.nu", "0.3", "0.25")
    one_line_error(path, sand(2, friction_angle=30.0), "material.friction_angle", "35.0", "30.0")
    one_line_error(path, sand(2, volume_correction=1.0), "material.volume_correction")
    one_line_error(files[("snow", 2)], snow(2, beta=0.5), "material.beta", "0.3", "0.5")
    # von Mises' yield stress is compared after rescaling E: 1e7 with 8e4 is not 1e10 with 8e4
    one_line_error(files[("metal", 2)], metal(2, E=1e7), "material.yield_stress", "80000.0", "80.0")


def test_bad_files_are_one_line_errors(files, tmp_path):
    one_line_error(tmp_path / "none.pt", sand(), "does not exist")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    one_line_error(junk, sand(), "not a TorchScript model file")
    good = files[("sand", 2)].read_bytes()
    cut = tmp_path / "truncated.pt"
    cut.write_bytes(good[: len(good) // 2])
    one_line_error(cut, sand(), "not a TorchScript model file")

    class Plain(torch.nn.Module):
        def forward(self, F: torch.Tensor, F0: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
            return (F * F).sum(dim=(-2, -1))

    plain = tmp_path / "plain.pt"
    torch.jit.script(Plain()).save(str(plain))
    one_line_error(plain, sand(), f"{METADATA_FILE!r} missing")
    broken = tmp_path / "broken.pt"
    torch.jit.save(torch.jit.script(Plain()), str(broken), _extra_files={METADATA_FILE: "{oops"})
    one_line_error(broken, sand(), "is not JSON")
    meta = make_metadata(sand(), Plain(), TrainingRanges((-0.1, 0.1), 0.1), {})
    del meta["training"]
    torch.jit.save(
        torch.jit.script(Plain()), str(broken), _extra_files={METADATA_FILE: json.dumps(meta)}
    )
    one_line_error(broken, sand(), "'training' missing")
    meta = make_metadata(sand(), Plain(), TrainingRanges((-0.1, 0.1), 0.1), {})
    meta["format_version"] = 99
    torch.jit.save(
        torch.jit.script(Plain()), str(broken), _extra_files={METADATA_FILE: json.dumps(meta)}
    )
    one_line_error(broken, sand(), "format_version", "99", "1")


def test_a_plain_energy_with_metadata_loads_and_differentiates(tmp_path):
    """Any TorchScript forward(F, F0, h) with valid metadata works (no frame/energy_in_frame)."""
    ref = NeoHookean(E=1e5, nu=0.3, rho=1000.0, dim=3)

    class NH(torch.nn.Module):
        def __init__(self, mu: float, lam: float) -> None:
            super().__init__()
            self.mu, self.lam = mu, lam

        def forward(self, F: torch.Tensor, F0: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
            logJ = torch.log(torch.det(F))
            trC = (F * F).sum(dim=(-2, -1))
            return 0.5 * self.mu * (trC - 3) - self.mu * logJ + 0.5 * self.lam * logJ * logJ

    path = tmp_path / "nh.pt"
    meta = make_metadata(ref, NH(ref.mu, ref.lam), TrainingRanges((-0.2, 0.2), 0.1), {})
    save_energy(NH(ref.mu, ref.lam), path, meta)
    model = load_energy(path, ref)
    rng = np.random.default_rng(0)
    F = np.eye(3) + 0.1 * rng.normal(size=(32, 3, 3))
    psi, P = model.gradient(F, F.copy(), np.zeros((32, 2)))
    np.testing.assert_allclose(psi, ref.energy_density(F), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(P, ref.first_piola(F), rtol=1e-10, atol=1e-6)
    with pytest.raises(ValueError, match="no closed-form gradient"):
        model.gradient(F, F.copy(), np.zeros((32, 2)), method="closed")


def test_young_modulus_rescales_the_energy(files):
    path = files[("sand", 2)]
    base = load_energy(path, sand())
    stiff = load_energy(path, sand(E=3.537e5 * 7.0))
    assert stiff.scale == pytest.approx(7.0)
    F, F0, h = batch(2, 16, np.random.default_rng(1))
    psi0, P0 = base.gradient(F, F0, h)
    psi1, P1 = stiff.gradient(F, F0, h)
    np.testing.assert_allclose(psi1, 7.0 * psi0, rtol=1e-13)
    np.testing.assert_allclose(P1, 7.0 * P0, rtol=1e-13)
    np.testing.assert_allclose(stiff.hessian(F, F0, h), 7.0 * base.hessian(F, F0, h), rtol=1e-12)
    # von Mises: E and yield stress scaled together is the same material up to units
    vm = load_energy(files[("metal", 2)], metal(E=1e7, sy=80.0))
    assert vm.scale == pytest.approx(1e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_energy_is_frame_indifferent_and_isotropic(files, dim):
    model = load_energy(files[("snow", dim)], snow(dim))
    rng = np.random.default_rng(2)
    F, F0, h = batch(dim, 64, rng)
    R = random_rotations(rng, 64, dim)
    Q = random_rotations(rng, 64, dim)
    psi = model.energy(F, F0, h)
    scale = np.abs(psi).max()
    np.testing.assert_allclose(model.energy(R @ F, R @ F0, h), psi, atol=1e-12 * scale)
    np.testing.assert_allclose(model.energy(F @ Q, F0 @ Q, h), psi, atol=1e-12 * scale)
    # the stress rotates with the frame: P(RF, RF0) = R P(F, F0)
    _, P = model.gradient(F, F0, h)
    _, PR = model.gradient(R @ F, R @ F0, h)
    np.testing.assert_allclose(PR, R @ P, atol=1e-10 * np.abs(P).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_and_hessian_match_finite_differences(files, dim):
    model = load_energy(files[("snow", dim)], snow(dim))
    rng = np.random.default_rng(3)
    n = 8
    F, F0, h = batch(dim, n, rng)
    _, P = model.gradient(F, F0, h)
    H = model.hessian(F, F0, h)
    d2 = dim * dim
    assert P.shape == (n, dim, dim) and H.shape == (n, d2, d2)
    np.testing.assert_allclose(H, H.transpose(0, 2, 1), rtol=0, atol=1e-12 * np.abs(H).max())
    eps = 1e-6
    fd_P = np.empty((n, d2))
    fd_H = np.empty((n, d2, d2))
    for k in range(d2):
        dF = np.zeros((n, d2))
        dF[:, k] = eps
        dF = dF.reshape(n, dim, dim)
        fd_P[:, k] = (model.energy(F + dF, F0, h) - model.energy(F - dF, F0, h)) / (2 * eps)
        Pp = model.gradient(F + dF, F0, h)[1].reshape(n, d2)
        Pm = model.gradient(F - dF, F0, h)[1].reshape(n, d2)
        fd_H[:, :, k] = (Pp - Pm) / (2 * eps)
    np.testing.assert_allclose(P.reshape(n, d2), fd_P, rtol=1e-6, atol=1e-6 * np.abs(P).max())
    np.testing.assert_allclose(H, fd_H, rtol=1e-5, atol=1e-5 * np.abs(H).max())
    # the closed form equals double backward to round-off
    H_ad = model.hessian(F, F0, h, autograd=True)
    np.testing.assert_allclose(H, H_ad, rtol=0, atol=1e-12 * np.abs(H).max())


def test_read_only_and_non_contiguous_inputs(files):
    model = load_energy(files[("sand", 2)], sand())
    F, F0, h = batch(2, 6, np.random.default_rng(6))
    ref = model.gradient(F, F0, h)[1]
    Fr = F.copy()
    Fr.flags.writeable = False
    Ft = np.ascontiguousarray(F.transpose(0, 2, 1)).transpose(0, 2, 1)  # same values, F order
    np.testing.assert_array_equal(model.gradient(Fr, F0, h)[1], ref)
    np.testing.assert_array_equal(model.gradient(Ft, F0, h)[1], ref)


def test_empty_batches(files):
    model = load_energy(files[("sand", 3)], sand(3))
    e = np.zeros((0, 3, 3))
    psi, P = model.gradient(e, e, np.zeros((0, 2)))
    assert psi.shape == (0,) and P.shape == (0, 3, 3)
    assert model.hessian(e, e, np.zeros((0, 2))).shape == (0, 9, 9)
    assert model.out_of_range(e, np.zeros((0, 2))) == 0.0


def test_out_of_range_counts_F0_and_hardening_outside_the_training_ranges(files):
    model = load_energy(files[("snow", 2)], snow(2))
    tr = model.metadata["training"]
    lo, hi = tr["log_stretch_range"]
    hlo, hhi = tr["hardening_ranges"]["log_jp"]
    n = 10
    F0 = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    h = np.zeros((n, 2))
    h[:, 0] = 0.5 * (hlo + hhi)
    assert model.out_of_range(F0, h) == 0.0
    F0[0] = np.diag([np.exp(hi + 0.01), 1.0])  # stretched beyond the range
    F0[1] = np.diag([1.0, np.exp(lo - 0.01)])  # compressed beyond it
    h[2, 0] = hlo - 0.1  # hardening state outside its range
    h[3, 1] = 123.0  # plastic_strain is not an input of Cam-Clay: ignored
    h[4, 0] = 5.0  # dilated powder: G is that of log_jp = 0, which is in range
    assert model.out_of_range(F0, h) == pytest.approx(0.3)
    same = h.copy()
    same[4, 0] = hhi  # clamped to the top of the range (any log_jp >= 0 gives the same G)
    np.testing.assert_array_equal(model.gradient(F0, F0, h)[1], model.gradient(F0, F0, same)[1])


@pytest.mark.parametrize("activation", ["softplus", "tanh", "silu"])
@pytest.mark.parametrize("dim", [2, 3])
def test_closed_form_hessian_equals_double_backward(tmp_path, dim, activation):
    m = snow(dim)
    model = load_energy(random_energy(m, tmp_path / "m.pt", seed=4, activation=activation), m)
    F, F0, h = batch(dim, 50, np.random.default_rng(5))
    H = model.hessian(F, F0, h)
    np.testing.assert_allclose(
        H, model.hessian(F, F0, h, autograd=True), rtol=0, atol=1e-12 * np.abs(H).max()
    )


@pytest.mark.parametrize("material", [snow, metal])
@pytest.mark.parametrize("activation", ["softplus", "tanh", "silu"])
@pytest.mark.parametrize("dim", [2, 3])
def test_closed_form_gradient_equals_backward(tmp_path, dim, activation, material):
    """With and without hardening inputs (Cam-Clay's log J_p; none for perfect von Mises)."""
    m = material(dim)
    model = load_energy(random_energy(m, tmp_path / "m.pt", seed=4, activation=activation), m)
    F, F0, h = batch(dim, 50, np.random.default_rng(5))
    psi, P = model.gradient(F, F0, h, method="closed")
    psi_ad, P_ad = model.gradient(F, F0, h, method="autograd")
    np.testing.assert_allclose(psi, psi_ad, rtol=0, atol=1e-13 * np.abs(psi_ad).max())
    np.testing.assert_allclose(P, P_ad, rtol=0, atol=1e-12 * np.abs(P_ad).max())
    assert not np.allclose(P, 0.0)
    # "auto" (the default) takes the closed form for a PlasticityNet file
    np.testing.assert_array_equal(model.gradient(F, F0, h)[1], P)


def test_softplus_from_its_slope_is_softplus_to_round_off_at_every_preactivation():
    """z − log sigmoid(z) against softplus = max(z, 0) + log1p(e^−|z|): within ε(|z| + 1),
    finite and 0 below the floor (σ(z) underflows to 0 at −745, whose log is −∞), its slope
    the sigmoid; the input left as it was. (torch's ``softplus`` returns z above 20, 2e-9 off.)"""
    z = torch.tensor([-1e4, -800.0, -745.5, SOFTPLUS_FLOOR, -40.0, -3.0, -1e-9, 0.0, 2.5, 36.0,
                      40.0, 800.0, 1e4], dtype=torch.float64)  # fmt: skip
    z = torch.cat([z, torch.linspace(-60.0, 60.0, 2001, dtype=torch.float64)])
    before = z.clone()
    a, s = _act1("softplus", z)
    assert torch.equal(z, before)
    assert torch.isfinite(a).all() and (a >= 0.0).all()
    eps = torch.finfo(torch.float64).eps
    bound = eps * (z.abs() + 1.0)
    exact = z.clamp(min=0.0) + torch.log1p(torch.exp(-z.abs()))
    assert ((a - exact).abs() <= bound).all()
    assert torch.equal(s[z >= SOFTPLUS_FLOOR], torch.sigmoid(z[z >= SOFTPLUS_FLOOR]))
    floor = torch.sigmoid(torch.tensor(SOFTPLUS_FLOOR, dtype=torch.float64))
    assert 0.0 < floor < 1e-300 and (s[z < SOFTPLUS_FLOOR] == floor).all()


@pytest.mark.parametrize("dim", [2, 3])
def test_the_mlp_passes_in_chunks_give_the_one_pass_values(tmp_path, dim):
    """The closed forms run the MLP over row chunks (``chunk_rows``): the same values as one
    pass, bit for bit, with a ragged last chunk and with the default chunk size."""
    m = snow(dim)
    parts = network_parts(load_energy(random_energy(m, tmp_path / "m.pt", seed=4), m).module)
    lin, act = parts.linears, parts.activation
    k = lin[0][0].shape[1]
    x = torch.from_numpy(np.random.default_rng(7).standard_normal((4 * chunk_rows(lin) + 5, k)))
    for fn in (mlp_input_gradient, mlp_input_hessian):
        whole = fn(lin, act, x, rows=0)
        for rows in (7, None):
            for a, b in zip(fn(lin, act, x, rows=rows), whole, strict=True):
                assert torch.equal(a, b), (fn.__name__, rows)


@pytest.mark.parametrize("dim", [2, 3])
def test_the_compiled_frame_gives_the_module_frame_energies(files, dim):
    """F₀'s frame comes from pnetsim's compiled SVD where that gives the module's energies; a
    module with another frame convention keeps its own."""
    model = load_energy(files[("sand", dim)], sand(dim))
    assert model.frame_agrees()
    F, F0, h = batch(dim, 64, np.random.default_rng(6))
    psi, P = model.gradient(F, F0, h)
    assert model._compiled_frame
    own = load_energy(files[("sand", dim)], sand(dim))
    own._compiled_frame = False
    psi_own, P_own = own.gradient(F, F0, h)
    np.testing.assert_allclose(psi, psi_own, rtol=1e-12, atol=1e-12 * np.abs(psi_own).max())
    np.testing.assert_allclose(P, P_own, rtol=1e-10, atol=1e-10 * np.abs(P_own).max())

    class Ascending:  # the same network, singular values in ascending order
        def __init__(self, module):
            self.module = module

        def frame(self, F0):
            U, l0, V = self.module.frame(F0)
            return U.flip(-1), l0.flip(-1), V.flip(-1)

        def energy_in_frame(self, *args):
            return self.module.energy_in_frame(*args)

    other = load_energy(files[("sand", dim)], sand(dim))
    other.module = Ascending(other.module)
    other._compiled_frame = other._f0 = None  # forget what loading evaluated
    assert not other.frame_agrees()
    other.gradient(F, F0, h)
    assert other._compiled_frame is False
