#!/usr/bin/env python
"""The network energy's gradient, closed form against autograd, by batch size (one thread).

    .venv/bin/python bench/network_gradient.py [models/snow2d.pt ...] [--sizes 50,200,...]

For each PlasticityNet file and batch size N it draws N pairs (F, F₀) near the identity,
caches F₀'s frame (as the solver's repeated calls find it) and prints the median wall time of
``EnergyModel.gradient`` through autograd and in closed form (``pnetsim.nn.derivatives``), and
their ratio. The closed form builds no autograd graph and runs the frame's algebra
(features, the chain rule through them) compiled, the MLP in torch; ``EnergyModel.gradient``
takes it for every PlasticityNet file since it measured faster at every size here
(docs/models.md, "Cost").

Then, per file and size, the MLP's pass alone (``mlp_input_gradient`` on random inputs): one
pass over all rows against passes over chunks of ``chunk_rows`` rows (the closed form's
default), each the best of ``--repeat`` alternated calls.

Last, per hidden width and size, softplus and its slope (the activation pass of a softplus MLP,
in place of the layer's rows × width pre-activations): torch's ``softplus`` beside ``sigmoid``
against the closed form's ``z − log sigmoid(z)`` (``derivatives._act1``), best of alternated
calls, with the largest difference of the two softplus values.
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))

from accuracy import material_of  # noqa: E402

from pnetsim.bench_implicit import median_seconds  # noqa: E402
from pnetsim.nn import load_energy  # noqa: E402
from pnetsim.nn.derivatives import _act1, chunk_rows, mlp_input_gradient  # noqa: E402

DEFAULT_MODELS = ("models/snow2d.pt", "models/sand2d.pt", "models/snow3d.pt", "models/sand3d.pt")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="*", default=[str(ROOT / m) for m in DEFAULT_MODELS])
    ap.add_argument("--sizes", default="50,200,500,1000,2000,5000,13000")
    ap.add_argument("--mlp-sizes", default="3000,6000,9000,13000,40000")
    ap.add_argument("--repeat", type=int, default=25)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("EnergyModel.gradient, median wall time in us (method='auto' takes the closed form)")
    print(f"{'model':<22} {'N':>6} {'autograd':>10} {'closed':>10} {'ratio':>6}")
    for path in args.models:
        material, meta = material_of(path)
        model = load_energy(path, material)
        d = meta["dim"]
        rng = np.random.default_rng(0)
        for n in (int(s) for s in args.sizes.split(",")):
            F0 = np.eye(d) + 0.02 * rng.standard_normal((n, d, d))
            F = F0 + 0.002 * rng.standard_normal((n, d, d))
            h = np.zeros((n, 2))
            repeat = max(5, 20000 // n)
            auto, closed = (
                1e6 * median_seconds(lambda m=method: model.gradient(F, F0, h, method=m), repeat)  # noqa: B023
                for method in ("autograd", "closed")
            )
            print(f"{Path(path).name:<22} {n:>6} {auto:>10.0f} {closed:>10.0f} "
                  f"{closed / auto:>6.2f}")  # fmt: skip
    print("\nthe MLP's input gradient alone, best of alternated calls in us: one pass, in chunks")
    print(f"{'model':<22} {'N':>6} {'rows':>5} {'one pass':>10} {'chunks':>10} {'ratio':>6}")
    for path in args.models:
        net = load_energy(path, material_of(path)[0]).closed_form
        rows = chunk_rows(net.linears)
        k = net.linears[0][0].shape[1]
        for n in (int(s) for s in args.mlp_sizes.split(",")):
            x = torch.from_numpy(np.random.default_rng(1).standard_normal((n, k)))
            calls = [
                partial(mlp_input_gradient, net.linears, net.activation, x, r) for r in (0, None)
            ]
            one, chunks = best_alternated(calls, args.repeat)
            print(f"{Path(path).name:<22} {n:>6} {rows:>5} {1e6 * one:>10.0f} "
                  f"{1e6 * chunks:>10.0f} {chunks / one:>6.2f}")  # fmt: skip
    print("\nsoftplus and its slope, best of alternated calls in us: torch's softplus + sigmoid,")
    print("z - log sigmoid(z) (the closed form's), their ratio and largest softplus difference")
    print(f"{'width':>5} {'N':>6} {'torch':>10} {'closed':>10} {'ratio':>6} {'max diff':>9}")
    for width in (16, 64):
        for n in (int(s) for s in args.mlp_sizes.split(",")):
            z = torch.from_numpy(4.0 * np.random.default_rng(2).standard_normal((n, width)))
            pair = (
                lambda z=z: (torch.nn.functional.softplus(z), torch.sigmoid(z)),
                partial(_act1, "softplus", z),
            )
            plain, closed = best_alternated(list(pair), args.repeat)
            diff = (pair[0]()[0] - pair[1]()[0]).abs().max().item()
            print(f"{width:>5} {n:>6} {1e6 * plain:>10.0f} {1e6 * closed:>10.0f} "
                  f"{closed / plain:>6.2f} {diff:>9.1e}")  # fmt: skip
    return 0


def best_alternated(calls: list, repeat: int) -> list[float]:
    """The best wall time of each call over ``repeat`` rounds that run them in turn (a machine
    whose speed drifts slows them alike)."""
    best = [float("inf")] * len(calls)
    with torch.no_grad():
        for _ in range(repeat):
            for i, call in enumerate(calls):
                t0 = time.perf_counter()
                call()
                best[i] = min(best[i], time.perf_counter() - t0)
    return best


if __name__ == "__main__":
    sys.exit(main())
