#!/usr/bin/env python
"""Print a model file's held-out accuracy and cost, from the file alone.

    .venv/bin/python train/accuracy.py models/sand2d.pt [models/snow2d.pt ...]

Rebuilds the material from the file's metadata, loads the file through ``load_energy`` (so
the contract is checked), draws fresh pairs (F, F₀, h) over the training ranges with a seed the
training never used, and prints the relative stress error ``‖∂NN/∂F − G‖ / max(‖G‖, 1e-2 μ)``
(median, p90, p99, max) against the targets (median ≤ 1 %, p99 ≤ 5 %), and the cost per particle
of ``EnergyModel.gradient`` / ``hessian`` on one thread. ``--run RUN/particles.h5`` also prints,
per frame of that run, the fraction of the material's particles whose recorded F and state lie
outside the training ranges (what ``EnergyModel.out_of_range`` reports at run time).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from pnetsim.constitutive import parse_material
from pnetsim.errors import PnetsimError
from pnetsim.nn import load_energy
from pnetsim.nn.ranges import TrainingRanges
from pnetsim.nn.torchscript import read_model
from pnetsim.nn.training import STRESS_FLOOR, sample

TARGET_MEDIAN, TARGET_P99 = 0.01, 0.05


def material_of(path: str, delta_gamma=None):
    """The material a model file was trained for, rebuilt from its metadata, and the metadata."""
    _, meta = read_model(path)
    table = dict(meta["material"])
    name = table.pop("name")
    kw = {"delta_gamma": delta_gamma} if delta_gamma is not None else {}
    return parse_material(name, table, meta["dim"], **kw), meta


def check(path: str, samples: int, seed: int, delta_gamma=None) -> dict:
    material, meta = material_of(path, delta_gamma)
    model = load_energy(path, material)
    tr = meta["training"]
    ranges = TrainingRanges(
        tuple(tr["log_stretch_range"]),
        tr["box"],
        {k: tuple(v) for k, v in tr["hardening_ranges"].items()},
    )
    data = sample(material, ranges, samples, np.random.default_rng(seed))
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    _, P = model.gradient(data.F, data.F0, data.h)
    t1 = time.perf_counter()
    model.hessian(data.F, data.F0, data.h)
    t2 = time.perf_counter()
    model.gradient(data.F, data.F0, data.h)  # frame cached: the solver's repeated calls
    t3 = time.perf_counter()
    g = np.linalg.norm(data.G, axis=(1, 2))
    err = np.linalg.norm(P - data.G, axis=(1, 2)) / np.maximum(g, STRESS_FLOOR * material.mu)
    n = data.F.shape[0]
    out = {
        "median": float(np.median(err)),
        "p90": float(np.quantile(err, 0.9)),
        "p99": float(np.quantile(err, 0.99)),
        "max": float(err.max()),
        "samples": n,
        "gradient_us": 1e6 * (t3 - t2) / n,
        "gradient_with_frame_us": 1e6 * (t1 - t0) / n,
        "hessian_us": 1e6 * (t2 - t1) / n,
    }
    ok = out["median"] <= TARGET_MEDIAN and out["p99"] <= TARGET_P99
    print(
        f"{path}: {material.name} ({meta['material']['elasticity']} + "
        f"{meta['material']['plasticity']}, {meta['dim']}D), {n} fresh held-out pairs: "
        f"relative stress error median {out['median']:.2e} p90 {out['p90']:.2e} "
        f"p99 {out['p99']:.2e} max {out['max']:.2e} -> targets {'met' if ok else 'NOT met'}; "
        f"per particle: gradient {out['gradient_us']:.2f} us "
        f"({out['gradient_with_frame_us']:.2f} us with the SVD of F0), "
        f"hessian {out['hessian_us']:.2f} us",
        flush=True,
    )
    return out


def check_run(path: str, run: str, delta_gamma=None) -> list[float]:
    """Fraction of the material's particles outside the model's training ranges, per frame of a
    run's particles.h5 (its recorded F and state; the material is matched by name)."""
    import h5py

    material, _ = material_of(path, delta_gamma)
    model = load_energy(path, material)
    fracs = []
    with h5py.File(run, "r") as f:
        names = [str(n) for n in np.atleast_1d(f.attrs["materials"])]
        index = names.index(material.name)
        frames = sorted(k for k in f if k.startswith("frame_"))
        for k in frames:
            g = f[k]
            rows = np.flatnonzero(g["material"][:] == index)
            h = np.stack([g["log_jp"][:][rows], g["plastic_strain"][:][rows]], axis=1)
            fracs.append(model.out_of_range(g["F"][:][rows], h))
    print(
        f"{path} on {run}: fraction of {material.name} particles outside the training ranges "
        f"per frame: max {max(fracs):.3f}, mean {np.mean(fracs):.3f}, last {fracs[-1]:.3f} "
        f"({len(fracs)} frames)",
        flush=True,
    )
    return fracs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("models", nargs="+")
    p.add_argument("--samples", type=int, default=20000)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--return-mapping", help="learned δγ model for neo_hookean + von_mises")
    p.add_argument("--run", help="also report out-of-range fractions on a run's particles.h5")
    args = p.parse_args(argv)
    dg = None
    if args.return_mapping:
        from pnetsim.nn.return_mapping import load_return_mapping

        dg = load_return_mapping(args.return_mapping)
    for path in args.models:
        try:
            check(path, args.samples, args.seed, dg)
        except PnetsimError as exc:
            p.error(str(exc))
        if args.run:
            try:
                check_run(path, args.run, dg)
            except (OSError, KeyError) as exc:
                p.error(f"--run {args.run}: not a run's particles.h5 ({exc})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
