#!/usr/bin/env python
"""Peak memory of a 3D implicit run against its particle count, extrapolated to 2 M particles.

    .venv/bin/python bench/implicit_memory.py [--ranks 1] [--steps 1] [--energy elastic]

Runs the ``pnetsim bench implicit`` worker on the 3D sand column at three resolutions
(``sand3d``, ``sand3d_medium``, ``sand3d_fine``: Δx × 1, × 0.8, × ½, so about 2× and 8× the
particles) and prints each run's peak resident set summed over ranks — the explicit warm-up, the
implicit solver (particle arrays, per-particle Hessian blocks, the matrix and GAMG's
hierarchy, numba's and PETSc's own memory) — and the growth from one resolution to the next
per added particle. The last growth, which no fixed cost (interpreter, libraries, compiled
kernels) enters, projects the peak at 2 M particles. The column at rest flows little during
the first steps, so the active grid (nodes with mass) is what the particles cover: the scene
at the resolution of a 2 M-particle run, not a denser or sparser one.
"""

from __future__ import annotations

import argparse
import sys

from pnetsim.bench_implicit import _launch

CASES = ("sand3d", "sand3d_medium", "sand3d_fine")
TARGET_PARTICLES = 2_000_000
MACHINE_GIB = 24.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ranks", type=int, default=1)
    ap.add_argument("--steps", type=int, default=1, help="timed implicit steps per case")
    ap.add_argument("--energy", default="elastic", help="as pnetsim bench implicit --energy")
    args = ap.parse_args(argv)
    records = [_launch(c, args.ranks, args.steps, args.energy, [], []) for c in CASES]
    print(f"peak resident set of a 3D implicit run, {args.ranks} rank(s), energy {args.energy}")
    print(f"{'case':<15}{'particles':>10}{'dofs':>9}{'peak MB':>10}{'growth kB/particle':>20}")
    slope = None
    for i, r in enumerate(records):
        if i:
            prev = records[i - 1]
            slope = (r["peak_rss_bytes"] - prev["peak_rss_bytes"]) / (
                r["particles"] - prev["particles"]
            )
        grow = "" if slope is None else f"{slope / 1e3:.2f}"
        peak = r["peak_rss_bytes"] / 1e6
        print(f"{r['case']:<15}{r['particles']:>10}{r['dofs']:>9}{peak:>10.0f}{grow:>20}")
    last = records[-1]
    projected = last["peak_rss_bytes"] + slope * (TARGET_PARTICLES - last["particles"])
    print(
        f"projected peak at {TARGET_PARTICLES / 1e6:g} M particles: {projected / 2**30:.1f} GiB "
        f"(this machine: {MACHINE_GIB:g} GiB), from the last growth ({slope / 1e3:.2f} kB "
        "per particle)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
