#!/usr/bin/env python
"""Train the neural return mapping δγ_θ for Neo-Hookean + von Mises (docs/models.md).

    .venv/bin/python train/return_mapping.py --scene runs/metal2d_stiff.toml --material metal \\
        --out models/metal2d_nh_return.pt

The scene's material is read as written, with ``elasticity`` forced to ``neo_hookean`` (the
learned return map exists for that combination only; von Mises on StVK-Hencky has a closed
form). Samples: principal log-strains with log J uniform in ``--log-j-range``, a random unit
deviatoric direction and ‖ε̂‖ uniform in (0, ``--box``], kept where y(Σ) > 0. Loss: the method's
``(y(Z_θ(Σ)) / σ_Y)²`` (pnetsim.nn.return_mapping). Writes the model, a JSON report (|y(Z)|/σ_Y
median / p99 / max on held-out states, max |det Z / det Σ − 1|, δγ against bisection) and a PNG
of the training curve.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pnetsim.errors import PnetsimError
from pnetsim.nn.return_mapping import (
    ReturnMappingNet,
    load_return_mapping,
    return_mapping_metadata,
    save_return_mapping,
)
from pnetsim.nn.training import scene_material

TARGET_MEDIAN = 1e-3


def learned_material(scene: str, name: str):
    """The scene's material ``name`` on Neo-Hookean, without hardening (``scene_material``)."""
    return scene_material(scene, name, {"elasticity": "neo_hookean", "hardening_modulus": None})[0]


def sample_sigma(rng, n, dim, log_j_range, box):
    lj = rng.uniform(*log_j_range, n)
    if dim == 2:
        n_hat = np.array([1.0, -1.0]) / np.sqrt(2.0) * rng.choice([-1.0, 1.0], n)[:, None]
    else:
        v = rng.normal(size=(n, 3))
        v -= v.mean(axis=1, keepdims=True)
        n_hat = v / np.linalg.norm(v, axis=1, keepdims=True)
    r = rng.uniform(0.0, box, n)
    return np.exp(lj[:, None] / dim + r[:, None] * n_hat)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scene", required=True)
    p.add_argument("--material", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--hidden", type=int, default=16)
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--samples", type=int, default=20000)
    p.add_argument("--log-j-range", type=float, nargs=2, default=(-0.15, 0.15))
    p.add_argument("--box", type=float, default=0.3, help="largest trial ‖ε̂‖")
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--lr", type=float, default=1e-2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    try:
        m = learned_material(args.scene, args.material)
    except PnetsimError as exc:
        p.error(str(exc))
    sig = sample_sigma(rng, args.samples, m.dim, args.log_j_range, args.box)
    sig = sig[m.yield_principal(sig) > 0.0]
    n_val = len(sig) // 10
    val, trn = torch.from_numpy(sig[:n_val]), torch.from_numpy(sig[n_val:])
    net = ReturnMappingNet(
        m.dim, m.mu, m.yield_stress, tuple(args.log_j_range), args.hidden, args.layers
    )
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.epochs, eta_min=args.lr * 1e-3)
    hist = []
    t0 = time.perf_counter()
    best, best_state = np.inf, None
    for epoch in range(args.epochs):
        perm = torch.randperm(trn.shape[0])
        for s in range(0, trn.shape[0], 1024):
            loss = (net.projected_yield(trn[perm[s : s + 1024]]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
        with torch.no_grad():
            vl = float((net.projected_yield(val) ** 2).mean())
        hist.append(vl)
        if vl < best:
            best, best_state = vl, {k: v.clone() for k, v in net.state_dict().items()}
        if (epoch + 1) % max(1, args.epochs // 10) == 0:
            print(f"epoch {epoch + 1}/{args.epochs}  held-out loss {vl:.3e}", flush=True)
    seconds = time.perf_counter() - t0
    net.load_state_dict(best_state)
    net.eval()
    # held-out evaluation through the numpy path LearnedVonMises uses
    test = sample_sigma(
        np.random.default_rng(args.seed + 1000), 20000, m.dim, args.log_j_range, args.box
    )
    test = test[m.yield_principal(test) > 0.0]
    with torch.no_grad():
        dg = net(torch.from_numpy(test)).numpy()
    z = m.project_principal(test, dg)
    y = np.abs(m.yield_principal(z)) / m.yield_stress
    det = np.abs(np.prod(z, axis=1) / np.prod(test, axis=1) - 1.0)
    exact = m.exact_delta_gamma(test)
    report = {
        "model": args.out,
        "material": {"name": m.name, "E": m.E, "nu": m.nu, "yield_stress": m.yield_stress},
        "dim": m.dim,
        "heldout_states": len(test),
        "y_rel_median": float(np.median(y)),
        "y_rel_p99": float(np.quantile(y, 0.99)),
        "y_rel_max": float(y.max()),
        "det_rel_max": float(det.max()),
        "delta_gamma_abs_err_max": float(np.abs(dg - exact).max()),
        "target_y_rel_median": TARGET_MEDIAN,
        "meets_target": bool(np.median(y) <= TARGET_MEDIAN),
        "training_seconds": round(seconds, 1),
        "options": vars(args),
    }
    meta = return_mapping_metadata(m, args.log_j_range, {"accuracy": report})
    out = save_return_mapping(net, args.out, meta)
    load_return_mapping(out, m)
    Path(out).with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.semilogy(np.arange(1, len(hist) + 1), hist)
    ax.set_xlabel("epoch")
    ax.set_ylabel("held-out mean (y(Z)/σ_Y)²")
    fig.tight_layout()
    fig.savefig(Path(out).with_suffix(".png"), dpi=110)
    print(
        f"{out}: |y(Z)|/sigma_Y median {report['y_rel_median']:.2e} p99 {report['y_rel_p99']:.2e} "
        f"max {report['y_rel_max']:.2e} (target median <= {TARGET_MEDIAN:.0e}: "
        f"{'met' if report['meets_target'] else 'NOT met'}); max |det Z/det F - 1| "
        f"{report['det_rel_max']:.1e}; trained in {seconds:.0f} s",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
