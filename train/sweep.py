#!/usr/bin/env python
"""Network size against accuracy and cost, for one material (docs/models.md, "Sizes").

    .venv/bin/python train/sweep.py --scene runs/sand2d.toml --material sand \\
        --sizes 16x2 32x2 64x2 32x3 [--epochs 40] [--tangent 0 1]

Trains each WIDTHxLAYERS network (same samples and seed) and prints its held-out relative stress
error next to the µs per particle of its gradient, frame (SVD of F₀) and Hessian on one thread.
"""

from __future__ import annotations

import argparse
import sys

from pnetsim.errors import PnetsimError
from pnetsim.nn.ranges import default_ranges
from pnetsim.nn.training import TrainConfig, gradient_cost_us, scene_material, train


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scene", required=True)
    p.add_argument("--material", required=True)
    p.add_argument("--sizes", nargs="+", default=["16x2", "32x2", "64x2", "32x3"])
    p.add_argument("--activations", nargs="+", default=["softplus"])
    p.add_argument("--tangent", type=float, nargs="+", default=[0.0])
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--samples", type=int, default=40000)
    p.add_argument("--box", type=float)
    args = p.parse_args(argv)
    try:
        m, _ = scene_material(args.scene, args.material)
    except PnetsimError as exc:
        p.error(str(exc))
    r = default_ranges(m)
    if args.box:
        r.box = args.box
    print(f"{args.scene} [{args.material}], box ±{r.box}, {args.samples} samples, {args.epochs} ep")
    print(
        "size     activation  tangent  median    p99       tangent-med  grad us  hess us  train s"
    )
    for size in args.sizes:
        w, n = (int(x) for x in size.split("x"))
        for act in args.activations:
            for tw in args.tangent:
                cfg = TrainConfig(
                    hidden=w,
                    layers=n,
                    activation=act,
                    epochs=args.epochs,
                    samples=args.samples,
                    tangent=tw,
                )
                res = train(m, r, cfg)
                acc = res.report["heldout"]
                c = gradient_cost_us(res.net, m.dim)
                print(
                    f"{size:8s} {act:10s}  {tw:<7g}  {acc['median']:.2e}  {acc['p99']:.2e}  "
                    f"{acc.get('tangent_median', float('nan')):.2e}     {c['gradient_us']:6.2f}"
                    f"   {c['hessian_us']:6.2f}   {res.report['training_seconds']:.0f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
