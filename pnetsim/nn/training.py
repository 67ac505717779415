"""Training a PlasticityNet energy: sampling (docs/method.md §4), the loss, evaluation and cost.

Samples: F₀ = U₀ diag(exp l₀) V₀ᵀ with l₀ uniform in the log-stretch range (each axis) and U₀,
V₀ uniform random rotations; F = U₀ R_a diag(exp(l₀ + δ)) R_bᵀ V₀ᵀ with δ uniform in ±box per
axis and R_a, R_b rotations by angles uniform in ±box (2D; in 3D rotation vectors with
components in ±box), so F covers a full d²-dimensional neighbourhood of F₀ (stretch, spin and
a turn of the principal axes); h uniform over its ranges. Targets ``G(F) =
material.target_stress(F, h)`` (vectorized, compiled).

Loss: ``mean ‖∂NN/∂F − G‖²_F / (‖G‖²_F + (μ·box)²)`` (relative per sample above the stress a
box-sized strain gives, absolute below it: with a small floor the many states where G vanishes
— sand in tension, at the tip — dominate and training collapses to a flat energy), plus
optionally (``tangent`` = w) the Sobolev term ``w · mean ‖(∂²NN/∂F²)W − DG·W‖² /
(‖DG·W‖² + μ²)`` with W a random unit direction and DG·W the central finite difference of G
along it (step 1e-6). DG is not symmetric where the material yields, so that term cannot vanish.
Accuracy: ``‖∂NN/∂F − G‖ / max(‖G‖, 1e-2 μ)`` on the held-out set (median, p90, p99, max; the
floor is the stress of a 0.5 % strain), and for the tangent ``‖HW − DG·W‖ / max(‖DG·W‖, 0.1 μ)``.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from pnetsim.constitutive.model import STATE_FIELDS, ConstitutiveModel
from pnetsim.nn.derivatives import network_parts, plasticitynet_hessian
from pnetsim.nn.network import PlasticityNet
from pnetsim.nn.ranges import TrainingRanges
from pnetsim.nn.torchscript import (
    DEFAULT_ACTIVATION,
    DEFAULT_HIDDEN,
    DEFAULT_LAYERS,
    build_network,
)

#: Stress floor of the relative error and loss, as a fraction of μ.
STRESS_FLOOR = 1e-2
#: Stress floor of the loss's per-sample normalization, as a fraction of μ·box.
LOSS_FLOOR = 1.0
#: Floors of the tangent error (metric) and of the tangent loss's normalization, times μ.
TANGENT_FLOOR = 0.1
TANGENT_LOSS_FLOOR = 1.0
FD_STEP = 1e-6


@dataclass
class TrainConfig:
    """Options of ``train/plasticitynet.py`` (defaults are the shipped models')."""

    hidden: int = DEFAULT_HIDDEN
    layers: int = DEFAULT_LAYERS
    activation: str = DEFAULT_ACTIVATION
    samples: int = 60_000
    holdout: float = 0.1
    rotation_box: float | None = None  # None: the stretch box
    epochs: int = 100
    batch: int = 512
    lr: float = 3e-3
    lr_final: float = 3e-5
    patience: int = 15
    seed: int = 0
    tangent: float = 0.0
    device: str = "cpu"
    threads: int = 1


@dataclass
class Dataset:
    F: np.ndarray
    F0: np.ndarray
    h: np.ndarray
    G: np.ndarray
    W: np.ndarray | None = None
    DGW: np.ndarray | None = None
    dropped: int = 0


@dataclass
class TrainResult:
    net: PlasticityNet
    history: dict[str, list[float]]
    report: dict[str, Any] = field(default_factory=dict)


def scene_material(
    scene, name: str, overrides: dict[str, Any] | None = None, **kwargs
) -> tuple[ConstitutiveModel, int]:
    """Material ``name`` of a scene file, parsed exactly as scenes are (``parse_material``), and
    its index in the scene's material order (the ``material`` column of particles.h5).
    ``overrides`` replaces keys of the table (``None`` values remove them). A file that cannot
    be read, is not TOML, lacks the material or ``domain.size``, or whose table the schema
    refuses is a ``SceneError`` naming the file (and the key)."""
    import tomllib
    from pathlib import Path

    from pnetsim.constitutive import parse_material
    from pnetsim.errors import SceneError

    try:
        data = tomllib.loads(Path(scene).read_text())
    except OSError as exc:
        raise SceneError(str(scene), exc.strerror or str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(str(scene), f"not a TOML scene file ({exc})") from None
    materials = data.get("materials", {})
    if name not in materials:
        raise SceneError(str(scene), f"no [materials.{name}]; it has {', '.join(materials)}")
    size = data.get("domain", {}).get("size")
    if not isinstance(size, list):
        raise SceneError(f"{scene}: domain.size", "missing: the material's dimension comes from it")
    table = dict(materials[name])
    for key, value in (overrides or {}).items():
        if value is None:
            table.pop(key, None)
        else:
            table[key] = value
    try:
        model = parse_material(name, table, len(size), **kwargs)
    except SceneError as exc:
        raise SceneError(f"{scene}: {exc.key}", exc.problem) from None
    return model, list(materials).index(name)


# --------------------------------------------------------------------------- sampling


def random_rotations(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """n rotations uniform on SO(d) (QR of Gaussian matrices with the sign fix)."""
    Q, R = np.linalg.qr(rng.normal(size=(n, d, d)))
    Q = Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    flip = np.linalg.det(Q) < 0.0
    Q[flip, :, 0] *= -1.0
    return Q


def small_rotations(rng: np.random.Generator, n: int, d: int, angle: float) -> np.ndarray:
    """Rotations by angles (2D) or rotation vectors (3D, per component) uniform in ±angle."""
    if d == 2:
        a = rng.uniform(-angle, angle, n)
        c, s = np.cos(a), np.sin(a)
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    w = rng.uniform(-angle, angle, (n, 3))
    th = np.linalg.norm(w, axis=1)
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K = K - K.transpose(0, 2, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(th > 1e-12, np.sin(th) / th, 1.0)
        b = np.where(th > 1e-12, (1.0 - np.cos(th)) / th**2, 0.5)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def sample(
    material: ConstitutiveModel,
    ranges: TrainingRanges,
    n: int,
    rng: np.random.Generator,
    rotation_box: float | None = None,
    tangent: bool = False,
) -> Dataset:
    """n training pairs (F, F₀, h, G(F)); rows whose target is not finite are dropped."""
    d = material.dim
    lo, hi = ranges.log_stretch
    box = ranges.box
    rb = box if rotation_box is None else rotation_box
    l0 = rng.uniform(lo, hi, (n, d))
    U0 = random_rotations(rng, n, d)
    V0 = random_rotations(rng, n, d)
    F0 = (U0 * np.exp(l0)[:, None, :]) @ V0.transpose(0, 2, 1)
    stretch = np.exp(l0 + rng.uniform(-box, box, (n, d)))
    Ua = U0 @ small_rotations(rng, n, d, rb)
    Vb = V0 @ small_rotations(rng, n, d, rb)
    F = (Ua * stretch[:, None, :]) @ Vb.transpose(0, 2, 1)
    h = material.initial_state(n)
    for name, (a, b) in ranges.hardening.items():
        h[:, STATE_FIELDS.index(name)] = rng.uniform(a, b, n)
    G = material.target_stress(F, h)
    ok = np.all(np.isfinite(G), axis=(1, 2))
    W = DGW = None
    if tangent:
        W = rng.normal(size=(n, d, d))
        W /= np.linalg.norm(W, axis=(1, 2), keepdims=True)
        Gp = material.target_stress(F + FD_STEP * W, h)
        Gm = material.target_stress(F - FD_STEP * W, h)
        DGW = (Gp - Gm) / (2.0 * FD_STEP)
        ok &= np.all(np.isfinite(DGW), axis=(1, 2))
    keep = np.flatnonzero(ok)
    pick = (lambda a: None if a is None else a[keep]) if keep.size < n else (lambda a: a)
    return Dataset(pick(F), pick(F0), pick(h), pick(G), pick(W), pick(DGW), n - keep.size)


# --------------------------------------------------------------------------- loss and evaluation


class _Tensors:
    """A dataset on the training device, with F₀'s frames computed once."""

    def __init__(
        self, net: PlasticityNet, data: Dataset, mu: float, box: float, device: torch.device
    ):
        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        with torch.no_grad():
            U0, l0, V0 = net.frame(torch.from_numpy(data.F0))
        self.n = data.F.shape[0]
        self.F, self.h, self.G = t(data.F), t(data.h), t(data.G)
        self.U0, self.l0, self.V0 = U0.to(device), l0.to(device), V0.to(device)
        floor = LOSS_FLOOR * mu * box
        self.wG = 1.0 / ((self.G**2).sum((1, 2)) + floor**2)
        self.W = self.DGW = self.wT = None
        if data.W is not None:
            self.W, self.DGW = t(data.W), t(data.DGW)
            self.wT = 1.0 / ((self.DGW**2).sum((1, 2)) + (TANGENT_LOSS_FLOOR * mu) ** 2)

    def losses(
        self, net: PlasticityNet, idx: torch.Tensor, tangent: float, graph: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(total, stress term, tangent term) over rows ``idx``; per-row stress terms too."""
        F = self.F[idx].clone().requires_grad_(True)
        psi = net.energy_in_frame(F, self.U0[idx], self.l0[idx], self.V0[idx], self.h[idx])
        want_t = tangent > 0.0 and self.W is not None
        (P,) = torch.autograd.grad(psi.sum(), F, create_graph=graph or want_t)
        rows = ((P - self.G[idx]) ** 2).sum((1, 2)) * self.wG[idx]
        ls = rows.mean()
        lt = torch.zeros((), dtype=ls.dtype, device=ls.device)
        if want_t:
            (HW,) = torch.autograd.grad((P * self.W[idx]).sum(), F, create_graph=graph)
            lt = (((HW - self.DGW[idx]) ** 2).sum((1, 2)) * self.wT[idx]).mean()
        return ls + tangent * lt, ls, lt


def evaluate(
    net: PlasticityNet, data: Dataset, mu: float, chunk: int = 8192
) -> dict[str, float | int]:
    """Relative stress errors ``‖∂NN/∂F − G‖ / max(‖G‖, 1e-2 μ)`` (and tangent errors if the
    dataset has directions) of ``net`` on ``data``, through the module's own ``forward``."""
    errs, terrs = [], []
    floor = STRESS_FLOOR * mu
    for s in range(0, data.F.shape[0], chunk):
        sl = slice(s, s + chunk)
        F = torch.from_numpy(np.ascontiguousarray(data.F[sl])).requires_grad_(True)
        psi = net(F, torch.from_numpy(data.F0[sl]), torch.from_numpy(data.h[sl]))
        want_t = data.W is not None
        (P,) = torch.autograd.grad(psi.sum(), F, create_graph=want_t)
        G = data.G[sl]
        diff = np.linalg.norm(P.detach().numpy() - G, axis=(1, 2))
        errs.append(diff / np.maximum(np.linalg.norm(G, axis=(1, 2)), floor))
        if want_t:
            W = torch.from_numpy(data.W[sl])
            (HW,) = torch.autograd.grad((P * W).sum(), F)
            ref = data.DGW[sl]
            td = np.linalg.norm(HW.numpy() - ref, axis=(1, 2))
            terrs.append(td / np.maximum(np.linalg.norm(ref, axis=(1, 2)), TANGENT_FLOOR * mu))
    e = np.concatenate(errs) if errs else np.zeros(0)
    out: dict[str, float | int] = {"samples": int(e.size)}
    if e.size:
        out |= {
            "median": float(np.median(e)),
            "p90": float(np.quantile(e, 0.9)),
            "p99": float(np.quantile(e, 0.99)),
            "max": float(e.max()),
        }
    if terrs:
        t = np.concatenate(terrs)
        out |= {"tangent_median": float(np.median(t)), "tangent_p90": float(np.quantile(t, 0.9))}
    return out


def gradient_cost_us(net: torch.nn.Module, dim: int, n: int = 20000, repeats: int = 5) -> dict:
    """Median µs per particle of ∂NN/∂F (frame reused, as EnergyModel does), of the frame (one
    SVD per F₀) and of the d²×d² Hessian (closed form, and by double backward), one torch
    thread, batch of n particles."""
    rng = np.random.default_rng(1)
    F0 = torch.from_numpy(np.eye(dim) + 0.05 * rng.normal(size=(n, dim, dim)))
    F = F0 + 0.02 * torch.from_numpy(rng.normal(size=(n, dim, dim)))
    h = torch.zeros(n, len(STATE_FIELDS), dtype=torch.float64)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tf, tg, th, tc = [], [], [], []
    try:
        for _ in range(repeats):
            t0 = time.perf_counter()
            with torch.no_grad():
                U0, l0, V0 = net.frame(F0)
            t1 = time.perf_counter()
            Ft = F.clone().requires_grad_(True)
            psi = net.energy_in_frame(Ft, U0, l0, V0, h)
            torch.autograd.grad(psi.sum(), Ft)
            t2 = time.perf_counter()
            Ft = F.clone().requires_grad_(True)
            psi = net.energy_in_frame(Ft, U0, l0, V0, h)
            (P,) = torch.autograd.grad(psi.sum(), Ft, create_graph=True)
            P = P.reshape(n, -1)
            for k in range(dim * dim):
                torch.autograd.grad(P[:, k].sum(), Ft, retain_graph=True)
            t3 = time.perf_counter()
            plasticitynet_hessian(network_parts(net), F, (U0, l0, V0), h)
            t4 = time.perf_counter()
            tf.append(t1 - t0)
            tg.append(t2 - t1)
            th.append(t3 - t2)
            tc.append(t4 - t3)
    finally:
        torch.set_num_threads(threads)
    us = 1e6 / n
    return {
        "gradient_us": float(np.median(tg) * us),
        "frame_us": float(np.median(tf) * us),
        "hessian_us": float(np.median(tc) * us),
        "hessian_double_backward_us": float(np.median(th) * us),
        "batch": n,
    }


# --------------------------------------------------------------------------- training


def _progress(stream=sys.stderr) -> Callable[[int, int, float, float, float], None]:
    """A plain-text progress bar: a live line on a terminal, a line per 10 % otherwise."""
    live = stream.isatty()
    last = [-1]

    def show(epoch: int, epochs: int, train: float, val: float, elapsed: float) -> None:
        frac = epoch / epochs
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        eta = elapsed / max(frac, 1e-9) * (1.0 - frac)
        line = (
            f"[{bar}] epoch {epoch}/{epochs}  train {train:.3e}  held-out {val:.3e}  "
            f"{elapsed:.0f} s, ~{eta:.0f} s left"
        )
        if live:
            stream.write("\r" + line + ("\n" if epoch == epochs else ""))
            stream.flush()
        elif int(10 * frac) > last[0] or epoch == epochs:
            last[0] = int(10 * frac)
            stream.write(line + "\n")
            stream.flush()

    return show


def train(
    material: ConstitutiveModel,
    ranges: TrainingRanges,
    cfg: TrainConfig,
    progress: Callable[[int, int, float, float, float], None] | None = None,
) -> TrainResult:
    """Train a PlasticityNet for ``material`` over ``ranges``; early stopping on the held-out
    loss (best epoch kept), Adam with a cosine learning-rate schedule from lr to lr_final."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    try:
        t_start = time.perf_counter()
        data = sample(material, ranges, cfg.samples, rng, cfg.rotation_box, cfg.tangent > 0.0)
        t_sample = time.perf_counter() - t_start
        n_val = max(1, round(cfg.holdout * data.F.shape[0]))
        val = _subset(data, slice(0, n_val))
        trn = _subset(data, slice(n_val, None))
        net = build_network(material, ranges, cfg.hidden, cfg.layers, cfg.activation)
        mu = material.mu
        tt = _Tensors(net, trn, mu, ranges.box, device)
        tv = _Tensors(net, val, mu, ranges.box, device)
        net = net.to(device)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        steps = max(1, math.ceil(tt.n / cfg.batch)) * cfg.epochs
        gamma = (cfg.lr_final / cfg.lr) if cfg.lr > 0 else 1.0
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda k: gamma + (1.0 - gamma) * 0.5 * (1.0 + math.cos(math.pi * k / steps))
        )
        history: dict[str, list[float]] = {
            "train": [],
            "val": [],
            "val_stress": [],
            "val_tangent": [],
            "lr": [],
        }
        vl, vs, vt = _val_losses(net, tv, cfg.tangent)  # epoch 0: the untrained network
        history["initial_val"] = [vl]
        best, best_state, best_epoch, stale = math.inf, None, 0, 0
        gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
        t_train = time.perf_counter()
        epoch = 0
        for epoch in range(1, cfg.epochs + 1):
            net.train()
            perm = torch.randperm(tt.n, generator=gen).to(device)
            total, count = 0.0, 0
            for s in range(0, tt.n, cfg.batch):
                idx = perm[s : s + cfg.batch]
                loss, _, _ = tt.losses(net, idx, cfg.tangent, graph=True)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * idx.numel()
                count += idx.numel()
            net.eval()
            vl, vs, vt = _val_losses(net, tv, cfg.tangent)
            history["train"].append(total / max(count, 1))
            history["val"].append(vl)
            history["val_stress"].append(vs)
            history["val_tangent"].append(vt)
            history["lr"].append(opt.param_groups[0]["lr"])
            if progress is not None:
                progress(epoch, cfg.epochs, history["train"][-1], vl, time.perf_counter() - t_start)
            if vl < best:
                best, best_epoch, stale = vl, epoch, 0
                best_state = copy.deepcopy(net.state_dict())
            else:
                stale += 1
                if stale >= cfg.patience:
                    if progress is not None:
                        elapsed = time.perf_counter() - t_start
                        progress(cfg.epochs, cfg.epochs, history["train"][-1], vl, elapsed)
                    break
        train_s = time.perf_counter() - t_train
        if best_state is not None:
            net.load_state_dict(best_state)
        net = net.cpu().eval()
        report = {
            "config": asdict(cfg),
            "samples_dropped": data.dropped,
            "train_samples": int(trn.F.shape[0]),
            "heldout_samples": int(val.F.shape[0]),
            "epochs_run": epoch,
            "best_epoch": best_epoch,
            "sampling_seconds": round(t_sample, 2),
            "training_seconds": round(train_s, 2),
            "heldout": evaluate(net, val, mu),
        }
        return TrainResult(net, history, report)
    finally:
        torch.set_num_threads(threads)


def _subset(d: Dataset, sl: slice) -> Dataset:
    def p(a):
        return None if a is None else a[sl]

    return Dataset(p(d.F), p(d.F0), p(d.h), p(d.G), p(d.W), p(d.DGW))


def _val_losses(net: PlasticityNet, tv: _Tensors, tangent: float) -> tuple[float, float, float]:
    tot = ls = lt = 0.0
    chunk = 8192
    for s in range(0, tv.n, chunk):
        idx = torch.arange(s, min(s + chunk, tv.n), device=tv.F.device)
        a, b, c = tv.losses(net, idx, tangent, graph=False)
        w = idx.numel() / tv.n
        tot += float(a.detach()) * w
        ls += float(b.detach()) * w
        lt += float(c.detach()) * w
    return tot, ls, lt
