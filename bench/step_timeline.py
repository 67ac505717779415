#!/usr/bin/env python
"""Each implicit step's wall time against its F₀ iterations, for one bench case (NN = ψ).

    .venv/bin/python bench/step_timeline.py [--case snow2d_impact] [--steps 100]

After one warm-up step it times every step of the case's window on one rank and prints, per
F₀ iteration count, how many steps took it and their mean and summed wall time, then the
least-squares fit ``t = a + b · F₀ iterations``: ``a`` is what a step costs whatever its loop
does (transfers, predictor, Newton matrix, return mapping), ``b`` what one more F₀ iteration
adds (a Newton step, an expansion point, the mixing). `pnetsim bench implicit` gives the
means; this says whether a case's time goes to steps or to iterations.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="snow2d_impact")
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args(argv)

    from mpi4py import MPI

    from pnetsim.bench_implicit import elastic_case

    integ, scene, n = elastic_case(args.case, MPI.COMM_SELF)
    dt = scene.integrator.dt
    integ.step(dt)  # compilation, first set-up
    times, counts = [], []
    for _ in range(args.steps):
        before = integ.stats["fixed_point"]
        t0 = time.perf_counter()
        integ.step(dt)
        times.append(1e3 * (time.perf_counter() - t0))
        counts.append(integ.stats["fixed_point"] - before)
    t, k = np.array(times), np.array(counts)
    print(f"{args.case}: {n} particles, {args.steps} steps after one warm-up, "
          f"{t.sum():.0f} ms in all, {t.mean():.2f} ms per step")  # fmt: skip
    print(f"{'F0 its':>6} {'steps':>6} {'mean ms':>8} {'sum ms':>8}")
    for c in np.unique(k):
        sel = k == c
        print(f"{c:>6} {sel.sum():>6} {t[sel].mean():>8.2f} {t[sel].sum():>8.0f}")
    if np.unique(k).size > 1:
        b, a = np.polyfit(k, t, 1)
        print(f"fit: {a:.2f} ms per step + {b:.2f} ms per F0 iteration")
    integ.destroy()
    integ.grid.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
