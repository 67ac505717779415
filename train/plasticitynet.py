#!/usr/bin/env python
"""Train a PlasticityNet energy for one material of a scene file (docs/models.md).

    .venv/bin/python train/plasticitynet.py --scene runs/sand2d.toml --material sand \\
        --out models/sand2d.pt

writes ``models/sand2d.pt`` (TorchScript + metadata, the model-file contract of
``pnetsim.nn.contract``), ``models/sand2d.json`` (accuracy, cost, timings, options) and
``models/sand2d.png`` (training curves). The material is read exactly as scenes describe it
(``[materials.NAME]`` of the scene file, docs/materials.md). F₀'s principal log-stretch range
and the hardening ranges default to the material's (``pnetsim.nn.ranges``), or come from a
ground-truth run with ``--range-from RUN/particles.h5``, or from ``--log-stretch-range``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

from pnetsim.errors import PnetsimError
from pnetsim.nn.ranges import TrainingRanges, default_ranges, ranges_from_run
from pnetsim.nn.torchscript import load_energy, make_metadata, save_energy
from pnetsim.nn.training import (
    TrainConfig,
    _progress,
    evaluate,
    gradient_cost_us,
    sample,
    scene_material,
    train,
)

#: Accuracy targets of issue 7 (held-out relative stress error).
TARGET_MEDIAN, TARGET_P99 = 0.01, 0.05


def plot_curves(history: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ep = np.arange(1, len(history["train"]) + 1)
    ax[0].semilogy(ep, history["train"], label="training loss")
    ax[0].semilogy(ep, history["val"], label="held-out loss")
    if any(v > 0 for v in history["val_tangent"]):
        ax[0].semilogy(ep, history["val_stress"], "--", label="held-out stress term")
        ax[0].semilogy(ep, history["val_tangent"], ":", label="held-out tangent term")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("mean relative squared error")
    ax[0].legend()
    ax[1].semilogy(ep, history["lr"])
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("learning rate")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _bounded(kind: type, low: float, high: float | None = None, closed: bool = True):
    """An argparse type: ``kind`` (int or float) in [low, high) (``closed``) or (low, high)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if value < low or (value == low and not closed) or (high is not None and value >= high):
            where = f"{'[' if closed else '('}{low:g}, {'∞' if high is None else f'{high:g}'})"
            raise argparse.ArgumentTypeError(f"must be in {where}, got {text}")
        return value

    return parse


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    d = TrainConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    count, positive = _bounded(int, 1), _bounded(float, 0.0, closed=False)
    p.add_argument("--scene", required=True, help="scene file (TOML) describing the material")
    p.add_argument("--material", required=True, help="name of its [materials.NAME] table")
    p.add_argument("--out", required=True, help="model file to write (.pt)")
    p.add_argument("--hidden", type=count, default=d.hidden, help="MLP width")
    p.add_argument("--layers", type=count, default=d.layers, help="hidden layers")
    p.add_argument("--activation", default=d.activation, choices=("softplus", "tanh", "silu"))
    p.add_argument(
        "--samples", type=_bounded(int, 100), default=d.samples, help="training + held-out pairs"
    )
    p.add_argument(
        "--holdout", type=_bounded(float, 0.0, 1.0, closed=False), default=d.holdout,
        help="held-out fraction",
    )  # fmt: skip
    p.add_argument("--box", type=positive, help="log-stretch box of F around F0 (±)")
    p.add_argument(
        "--rotation-box", type=_bounded(float, 0.0), help="relative rotation angles (±rad)"
    )
    p.add_argument("--log-stretch-range", type=float, nargs=2, metavar=("LO", "HI"))
    p.add_argument("--range-from", help="take the ranges from a run's particles.h5")
    p.add_argument("--epochs", type=count, default=d.epochs)
    p.add_argument("--batch", type=count, default=d.batch)
    p.add_argument("--lr", type=positive, default=d.lr, help="initial learning rate (Adam)")
    p.add_argument("--lr-final", type=positive, default=d.lr_final, help="cosine schedule's end")
    p.add_argument("--patience", type=count, default=d.patience, help="early-stopping epochs")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument(
        "--tangent", type=_bounded(float, 0.0), default=d.tangent, help="Sobolev term weight"
    )
    p.add_argument(
        "--device", default="auto", choices=("auto", "cpu", "cuda"), help="auto: CUDA if present"
    )
    p.add_argument("--threads", type=count, default=d.threads, help="torch threads")
    p.add_argument("--return-mapping", help="learned δγ model for neo_hookean + von_mises")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of the material table (VALUE in TOML; KEY= removes it)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.log_stretch_range and not args.log_stretch_range[0] < args.log_stretch_range[1]:
        p.error(f"--log-stretch-range: LO < HI, got {args.log_stretch_range}")
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: this torch has no CUDA device (use cpu or auto)")
    args.error = p.error
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    kwargs = {}
    if args.return_mapping:
        kwargs["delta_gamma"] = args.return_mapping  # LearnedVonMises loads and checks it
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        try:
            overrides[key.strip()] = tomllib.loads(f"v = {value}")["v"] if value.strip() else None
        except tomllib.TOMLDecodeError:
            args.error(f'--set {item}: VALUE must be a TOML value (3e5, true, "text")')
    try:  # what the inputs say, before any training: each error names its file or key
        material, index = scene_material(args.scene, args.material, overrides, **kwargs)
    except PnetsimError as exc:
        args.error(str(exc))
    ranges = default_ranges(material)
    box = args.box if args.box is not None else ranges.box
    how = "material defaults (pnetsim.nn.ranges)"
    if args.range_from:
        try:
            ranges = ranges_from_run(args.range_from, material, index, box)
        except (OSError, KeyError, ValueError) as exc:
            args.error(f"--range-from {args.range_from}: not a run's particles.h5 ({exc})")
        how = f"from {args.range_from} (0.1-99.9 percentiles)"
    if args.log_stretch_range:
        ranges = TrainingRanges(tuple(args.log_stretch_range), box, ranges.hardening)
        how = "--log-stretch-range"
    ranges.box = box
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    cfg = TrainConfig(
        hidden=args.hidden,
        layers=args.layers,
        activation=args.activation,
        samples=args.samples,
        holdout=args.holdout,
        rotation_box=args.rotation_box,
        epochs=args.epochs,
        batch=args.batch,
        lr=args.lr,
        lr_final=args.lr_final,
        patience=args.patience,
        seed=args.seed,
        tangent=args.tangent,
        device=device,
        threads=args.threads,
    )
    out = Path(args.out)
    print(
        f"training {material!r}\n  F0 log-stretch range {ranges.log_stretch} ({how}), "
        f"box ±{ranges.box}, hardening {ranges.hardening or 'none'}; device {device}",
        flush=True,
    )
    t0 = time.perf_counter()
    result = train(material, ranges, cfg, progress=None if args.quiet else _progress())
    wall = time.perf_counter() - t0
    report = result.report
    report["cost"] = gradient_cost_us(result.net, material.dim)
    acc = report["heldout"]
    # The same F0 distribution with smaller boxes, and tangent errors (FD of G) for every model:
    # G is not integrable, so the error grows with the box whatever the network (integrability.py).
    rng = np.random.default_rng(cfg.seed + 777)
    by_box = {}
    for frac in (0.1, 0.3, 1.0):
        sub = TrainingRanges(ranges.log_stretch, ranges.box * frac, ranges.hardening)
        data = sample(material, sub, 5000, rng, None, tangent=True)
        by_box[f"{ranges.box * frac:.3g}"] = evaluate(result.net, data, material.mu)
    report["heldout_by_box"] = by_box
    training = {
        "samples": cfg.samples,
        "seed": cfg.seed,
        "tangent_weight": cfg.tangent,
        "range_source": how,
        "return_mapping": args.return_mapping,
        "material_overrides": args.set,
        "seconds": round(wall, 1),
    }
    arch = {"hidden": cfg.hidden, "layers": cfg.layers, "activation": cfg.activation}
    meta = make_metadata(material, result.net, ranges, arch, training, acc)
    save_energy(result.net, out, meta)
    load_energy(out, material)  # the file meets the contract it claims
    png = out.with_suffix(".png")
    plot_curves(result.history, png, f"{out.name}: {args.material} ({args.scene})")
    full = {
        "model": str(out),
        "command": " ".join(shlex.quote(a) for a in ["python", *sys.argv]),
        "scene": args.scene,
        "material": args.material,
        "ranges": ranges.as_metadata() | {"source": how},
        "wall_seconds": round(wall, 1),
        "targets": {"median": TARGET_MEDIAN, "p99": TARGET_P99},
        "meets_targets": bool(acc["median"] <= TARGET_MEDIAN and acc["p99"] <= TARGET_P99),
        "curves": str(png),
        **report,
    }
    out.with_suffix(".json").write_text(json.dumps(full, indent=1) + "\n")
    c = report["cost"]
    print(
        f"{out}: held-out relative stress error median {acc['median']:.2e}, "
        f"p99 {acc['p99']:.2e}, max {acc['max']:.2e} ({acc['samples']} samples; targets "
        f"{TARGET_MEDIAN:.0e} / {TARGET_P99:.0e}: {'met' if full['meets_targets'] else 'NOT met'})"
        + (f"; tangent median {acc['tangent_median']:.2e}" if "tangent_median" in acc else "")
        + f"\n  cost per particle (1 thread): gradient {c['gradient_us']:.2f} us, frame "
        f"{c['frame_us']:.2f} us, hessian {c['hessian_us']:.2f} us (double backward "
        f"{c['hessian_double_backward_us']:.2f} us); trained in {wall:.0f} s "
        f"({report['epochs_run']} epochs, best {report['best_epoch']})",
        flush=True,
    )
    for b, e in by_box.items():
        print(
            f"  box ±{b}: stress error median {e['median']:.2e} p99 {e['p99']:.2e}; "
            f"tangent error median {e['tangent_median']:.2e}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
