"""TorchScript energies NN_θ(F, F₀; h) (docs/method.md §4) evaluated on particle arrays.

A model file is a TorchScript module whose ``forward(F, F0, h)`` takes float64 tensors
``F, F0: (N, d, d)`` and ``h: (N, len(STATE_FIELDS))`` and returns the energy density per
particle ``(N,)``, saved with the metadata of ``pnetsim.nn.contract``. PlasticityNet files also
export ``frame(F0)`` and ``energy_in_frame(F, U0, l0, V0, h)``: :class:`EnergyModel` then
computes F₀'s SVD once per F₀ array (the implicit solver evaluates many F for one F₀), with
pnetsim's compiled SVD where the module's energies in that frame are the ones in its own
(``frame_agrees``; torch's batched SVD is 80x slower in 2D, 7x in 3D).

``EnergyModel`` returns NN and its derivatives only; the relaxed energy's linear correction and
μ_s term (docs/method.md §4) are the integrator's. Inputs and outputs are float64 numpy; one
torch thread per MPI rank.
"""

from __future__ import annotations

import math
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from pnetsim.constitutive.model import STATE_FIELDS, ConstitutiveModel
from pnetsim.constitutive.svd import svd
from pnetsim.nn.contract import (
    FORMAT,
    FORMAT_VERSION,
    METADATA_FILE,
    UNITS,
    ModelContractError,
    check_metadata,
    dump_metadata,
    hardening_inputs,
    hardening_saturation,
    material_table,
    parse_metadata,
)
from pnetsim.nn.derivatives import (
    NetworkParts,
    is_plasticitynet,
    network_parts,
    plasticitynet_gradient,
    plasticitynet_hessian,
)
from pnetsim.nn.network import SIGMA_FLOOR, PlasticityNet
from pnetsim.nn.ranges import TrainingRanges, default_ranges, principal_log_stretches

#: The production architecture (``random_energy``, and ``train/plasticitynet.py``'s defaults).
DEFAULT_HIDDEN = 32
DEFAULT_LAYERS = 2
DEFAULT_ACTIVATION = "softplus"
#: Relative slack on the training ranges before a particle counts as out of range.
RANGE_SLACK = 1e-9


@contextmanager
def quiet_jit():
    """torch 2.13 deprecates TorchScript (jit.script/save/load) with a warning on every call; the
    model-file contract (issue 7) is TorchScript, so those warnings say nothing to our users."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r".*torch\.jit.*deprecated", DeprecationWarning)
        yield


def _t(a: np.ndarray) -> torch.Tensor:
    """A float64 tensor sharing ``a``'s memory when it can (read-only arrays are copied)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return torch.from_numpy(a if a.flags.writeable else a.copy())


def compiled_frame(F0: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``PlasticityNet.frame`` by pnetsim's compiled rotation-signed SVD (the same convention:
    U₀, V₀ ∈ SO(d), σ descending, the reflection on the last): (U₀, log max(σ, floor), V₀)."""
    U, S, V = svd(F0)
    return (
        torch.from_numpy(U),
        torch.from_numpy(np.log(np.maximum(S, SIGMA_FLOOR))),
        torch.from_numpy(V),
    )


#: How ``EnergyModel.gradient`` differentiates the network.
GradientMethod = Literal["auto", "autograd", "closed"]


@dataclass
class EnergyModel:
    """A loaded energy, checked against one material; ``scale`` = E_scene / E_model."""

    module: torch.jit.ScriptModule
    dim: int
    path: Path
    metadata: dict[str, Any] = field(default_factory=dict)
    scale: float = 1.0
    _f0: np.ndarray | None = field(default=None, repr=False)
    _frame: tuple | None = field(default=None, repr=False)
    _compiled_frame: bool | None = field(default=None, repr=False)

    @property
    def split(self) -> bool:
        return hasattr(self.module, "energy_in_frame") and hasattr(self.module, "frame")

    @cached_property
    def closed_form(self) -> NetworkParts | None:
        """The module's ``NetworkParts`` where the closed-form derivatives apply (a
        PlasticityNet with the split frame), else None; read once."""
        return network_parts(self.module) if self.split and is_plasticitynet(self.module) else None

    def _frame_of(self, F0: np.ndarray) -> tuple:
        """F₀'s frame, reused while the same F₀ values come back (one SVD per F₀ iterate)."""
        if self._f0 is None or self._f0.shape != F0.shape or not np.array_equal(self._f0, F0):
            if self._compiled_frame is None:
                self._compiled_frame = self.frame_agrees()
            self._frame = (compiled_frame if self._compiled_frame else self._module_frame)(F0)
            self._f0 = np.array(F0, dtype=np.float64, copy=True)
        return self._frame

    def _module_frame(self, F0: np.ndarray) -> tuple:
        with torch.no_grad():
            return tuple(self.module.frame(_t(F0)))

    def frame_agrees(self, n: int = 64, rtol: float = 1e-12) -> bool:
        """Whether the module's energies in ``compiled_frame`` are those in its own ``frame``,
        on ``n`` random F₀ (reflections and a near-repeated pair of singular values among them)
        and F near each, to ``rtol``. The frames themselves may differ by column signs."""
        rng = np.random.default_rng(0)
        d = self.dim
        F0 = np.eye(d) + 0.2 * rng.standard_normal((n, d, d))
        F0[: n // 4, 0] *= -1.0
        F0[n // 4] = np.diag(np.r_[1.1, 1.1 + 1e-9, 0.9][:d])
        F = _t(F0 + 0.02 * rng.standard_normal(F0.shape))
        h = _t(np.zeros((n, len(STATE_FIELDS))))
        with torch.no_grad():
            mine = self.module.energy_in_frame(F, *compiled_frame(F0), h).numpy()
            theirs = self.module.energy_in_frame(F, *self._module_frame(F0), h).numpy()
        return bool(np.allclose(mine, theirs, rtol=rtol, atol=rtol * np.abs(theirs).max()))

    def _clamped(self, h: np.ndarray) -> np.ndarray:
        """h with the saturating columns (contract.hardening_saturation: G is the same for every
        value above the threshold) clamped at the top of their training range, if that lies
        above the threshold: exact for G, and inside the region the network learned (clamping
        at the threshold itself would put those particles on the kink of p₀(log J_p))."""
        tr = self.metadata.get("training", {})
        for name, threshold in tr.get("hardening_saturation", {}).items():
            hi = tr.get("hardening_ranges", {}).get(name, (None, threshold))[1]
            upper = max(threshold, hi)
            k = STATE_FIELDS.index(name)
            if np.any(h[:, k] > upper):
                h = h.copy()
                np.minimum(h[:, k], upper, out=h[:, k])
        return h

    def _energy(self, Ft: torch.Tensor, F0: np.ndarray, h: np.ndarray) -> torch.Tensor:
        ht = _t(self._clamped(h))
        if self.split:
            U0, l0, V0 = self._frame_of(F0)
            return self.module.energy_in_frame(Ft, U0, l0, V0, ht)
        return self.module(Ft, _t(F0), ht)

    def _check(self, F: np.ndarray, F0: np.ndarray, h: np.ndarray) -> int:
        d = self.dim
        n = F.shape[0]
        if F.shape != (n, d, d) or F0.shape != (n, d, d):
            raise ValueError(f"F and F0 must be ({n}, {d}, {d}), got {F.shape} and {F0.shape}")
        if h.shape != (n, len(STATE_FIELDS)):
            raise ValueError(f"h must be ({n}, {len(STATE_FIELDS)}), got {h.shape}")
        return n

    def gradient(
        self, F: np.ndarray, F0: np.ndarray, h: np.ndarray, method: GradientMethod = "auto"
    ) -> tuple[np.ndarray, np.ndarray]:
        """NN (N,) and P = ∂NN/∂F (N, d, d), E-rescaled.

        ``method``: ``"closed"``, the closed form of ``pnetsim.nn.derivatives`` (PlasticityNet
        files only: no autograd graph, the frame's algebra compiled); ``"autograd"``, backward
        through the module; ``"auto"``, the closed form where the file is a PlasticityNet (it
        took 0.12–0.72 of autograd's time from 100 to 13 000 particles in 2D and 3D,
        ``bench/network_gradient.py``), else autograd."""
        n = self._check(F, F0, h)
        if n == 0:
            return np.zeros(0), np.zeros((0, self.dim, self.dim))
        if method == "closed" and self.closed_form is None:
            raise ValueError(f"{self.path}: no closed-form gradient (not a PlasticityNet)")
        if method == "auto":
            method = "closed" if self.closed_form is not None else "autograd"
        if method == "closed":
            fr = self._frame_of(F0)
            psi, P = plasticitynet_gradient(self.closed_form, _t(F), fr, _t(self._clamped(h)))
            return self.scale * psi.numpy(), self.scale * P.numpy()
        Ft = _t(F).requires_grad_(True)
        psi = self._energy(Ft, F0, h)
        (P,) = torch.autograd.grad(psi.sum(), Ft)
        return self.scale * psi.detach().numpy(), self.scale * P.numpy()

    def energy_and_stress(
        self, F: np.ndarray, F0: np.ndarray, h: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Alias of :meth:`gradient` (the name of the first release)."""
        return self.gradient(F, F0, h)

    def energy(self, F: np.ndarray, F0: np.ndarray, h: np.ndarray) -> np.ndarray:
        """NN (N,) only."""
        n = self._check(F, F0, h)
        if n == 0:
            return np.zeros(0)
        with torch.no_grad():
            return self.scale * self._energy(_t(F), F0, h).numpy()

    def hessian(
        self, F: np.ndarray, F0: np.ndarray, h: np.ndarray, autograd: bool = False
    ) -> np.ndarray:
        """∂²NN/∂F² (N, d², d²), F flattened row-major (index a·d + b), symmetrized.

        PlasticityNet files: the closed form of ``pnetsim.nn.derivatives`` (one batched pass).
        Other modules, or ``autograd=True``: double backward, one backward pass per row of the
        d²×d² block, which measured faster than ``is_grads_batched`` and torch.func
        (docs/models.md, "Cost").
        """
        n = self._check(F, F0, h)
        d2 = self.dim * self.dim
        if n == 0:
            return np.zeros((0, d2, d2))
        if not autograd and self.closed_form is not None:
            fr = self._frame_of(F0)
            H = plasticitynet_hessian(self.closed_form, _t(F), fr, _t(self._clamped(h))).numpy()
            return self.scale * 0.5 * (H + H.transpose(0, 2, 1))
        Ft = _t(F).requires_grad_(True)
        psi = self._energy(Ft, F0, h)
        (P,) = torch.autograd.grad(psi.sum(), Ft, create_graph=True)
        P = P.reshape(n, d2)
        H = np.empty((n, d2, d2))
        for k in range(d2):
            (row,) = torch.autograd.grad(P[:, k].sum(), Ft, retain_graph=k < d2 - 1)
            H[:, k, :] = row.reshape(n, d2).numpy()
        H = 0.5 * (H + H.transpose(0, 2, 1))
        return self.scale * H

    def out_of_range(self, F0: np.ndarray, h: np.ndarray) -> float:
        """Fraction of particles whose F₀ principal log-stretches or read hardening columns lie
        outside the training ranges of the metadata."""
        n = F0.shape[0]
        return float(np.count_nonzero(self.outside(F0, h))) / n if n else 0.0

    def outside(self, F0: np.ndarray, h: np.ndarray) -> np.ndarray:
        """Per particle: F₀'s principal log-stretches or a read hardening column outside the
        training ranges of the metadata (``(N,)`` bool)."""
        tr = self.metadata.get("training", {})
        lo, hi = tr.get("log_stretch_range", (-math.inf, math.inf))
        slack = RANGE_SLACK * max(1.0, abs(lo), abs(hi))
        logs = principal_log_stretches(np.asarray(F0, dtype=np.float64))
        h = self._clamped(h)
        bad = np.any((logs < lo - slack) | (logs > hi + slack), axis=1)
        for name, (a, b) in tr.get("hardening_ranges", {}).items():
            if name in STATE_FIELDS:
                col = h[:, STATE_FIELDS.index(name)]
                s = RANGE_SLACK * max(1.0, abs(a), abs(b))
                bad |= (col < a - s) | (col > b + s)
        return bad


def read_model(path: str | Path) -> tuple[torch.jit.ScriptModule, dict]:
    """A model file's TorchScript module and parsed metadata, unchecked against any material;
    a missing or corrupt file, or missing metadata, is a :class:`ModelContractError`."""
    path = Path(path)
    if not path.is_file():
        raise ModelContractError(f"{path}: energy model file does not exist")
    extra = {METADATA_FILE: ""}
    try:
        with quiet_jit():
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:  # torch raises RuntimeError, ValueError or its own types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelContractError(f"{path}: not a TorchScript model file ({first})") from None
    return module, parse_metadata(str(path), extra[METADATA_FILE])


def load_energy(path: str | Path, material: ConstitutiveModel) -> EnergyModel:
    """Load a model file and check its metadata against the scene's ``material``.

    Raises :class:`ModelContractError` (one line, naming the key and both values) on a missing or
    corrupt file, missing metadata, another material kind, dimension, ν or plastic parameter, or
    a module that fails a probe evaluation. A different E rescales the energy (contract docs).
    """
    path = Path(path)
    torch.set_num_threads(1)  # one thread per MPI rank
    module, meta = read_model(path)
    scale = check_metadata(str(path), meta, material)
    model = EnergyModel(module.double().eval(), material.dim, path, meta, scale)
    d = material.dim
    eye = np.broadcast_to(np.eye(d), (2, d, d)).copy()
    try:
        psi, P = model.gradient(eye * 1.01, eye, material.initial_state(2))
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelContractError(
            f"{path}: forward(F, F0, h) failed on a {d}D probe: {first}"
        ) from None
    if psi.shape != (2,) or not np.all(np.isfinite(psi)) or not np.all(np.isfinite(P)):
        raise ModelContractError(
            f"{path}: forward(F, F0, h) must return a finite energy per particle, shape (N,); "
            f"got shape {tuple(psi.shape)}"
        )
    return model


def build_network(
    material: ConstitutiveModel,
    ranges: TrainingRanges,
    hidden: int = DEFAULT_HIDDEN,
    layers: int = DEFAULT_LAYERS,
    activation: str = DEFAULT_ACTIVATION,
) -> PlasticityNet:
    """An untrained PlasticityNet for ``material`` over ``ranges`` (energy scale μ)."""
    cols = hardening_inputs(material)
    return PlasticityNet(
        material.dim,
        hidden=hidden,
        layers=layers,
        activation=activation,
        h_columns=tuple(STATE_FIELDS.index(c) for c in cols),
        h_ranges=tuple(ranges.hardening[c] for c in cols),
        log_stretch_range=ranges.log_stretch,
        box=ranges.box,
        energy_scale=material.mu,
    )


def make_metadata(
    material: ConstitutiveModel,
    net: torch.nn.Module,
    ranges: TrainingRanges,
    architecture: dict[str, Any],
    training: dict[str, Any] | None = None,
    accuracy: dict[str, Any] | None = None,
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "dim": material.dim,
        "material": material_table(material),
        "hardening_inputs": list(hardening_inputs(material)),
        "training": ranges.as_metadata()
        | {"hardening_saturation": hardening_saturation(material)}
        | (training or {}),
        "units": UNITS,
        "architecture": architecture
        | (
            {"energy_scale": net.energy_scale, "box": net.box}
            if isinstance(net, PlasticityNet)
            else {}
        ),
        "accuracy": accuracy or {},
    }


def save_energy(net: torch.nn.Module, path: str | Path, metadata: dict[str, Any]) -> Path:
    """Script ``net`` and write it with ``metadata`` as the model file ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with quiet_jit():
        scripted = torch.jit.script(net.cpu().double().eval())
        torch.jit.save(scripted, str(path), _extra_files={METADATA_FILE: dump_metadata(metadata)})
    return path


def random_energy(
    material: ConstitutiveModel,
    path: str | Path,
    seed: int = 0,
    hidden: int = DEFAULT_HIDDEN,
    layers: int = DEFAULT_LAYERS,
    activation: str = DEFAULT_ACTIVATION,
) -> Path:
    """Write a randomly initialized network of the production architecture, with valid metadata
    for ``material`` over its default ranges (for cost benchmarks; its stresses are noise)."""
    torch.manual_seed(seed)
    ranges = default_ranges(material)
    net = build_network(material, ranges, hidden, layers, activation)
    arch = {"hidden": hidden, "layers": layers, "activation": activation}
    meta = make_metadata(material, net, ranges, arch, {"random": True, "seed": seed})
    return save_energy(net, path, meta)
