#!/usr/bin/env python
"""How many of a bench case's F₀ iterations serve only a few unconverged DOFs (NN = ψ).

    .venv/bin/python bench/fixed_point_tail.py [--case snow2d_impact] [--fraction 0.01] [--dofs 5]

Runs the case's implicit window with ``-pnetsim_fixed_point_monitor`` (one rank) and counts
the F₀ iterations that follow an iteration whose change exceeded the tolerance on at most
``--fraction`` of the DOFs, or on at most ``--dofs`` DOFs: iterations a solve restricted to the
neighbourhood of those DOFs could take instead of a global one. It prints the counts and the
share of all F₀ iterations; `bench/step_timeline.py` says what an iteration costs.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(r"step (\d+), F0 iteration (\d+): .*; (\d+) of (\d+) DOFs above")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="snow2d_impact")
    ap.add_argument("--fraction", type=float, default=0.01)
    ap.add_argument("--dofs", type=int, default=5)
    args = ap.parse_args(argv)
    cmd = [sys.executable, "-m", "pnetsim.bench_implicit", "--worker", args.case, "--energy",
           "elastic", "--", "-pnetsim_fixed_point_monitor"]  # fmt: skip
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    steps: dict[int, list[tuple[int, int]]] = {}
    for m in LINE.finditer(out):
        step, _, above, total = map(int, m.groups())
        steps.setdefault(step, []).append((above, total))
    n = sum(len(its) for its in steps.values())
    few = sum(a <= args.fraction * t for its in steps.values() for a, t in its[:-1])
    very_few = sum(a <= args.dofs for its in steps.values() for a, _ in its[:-1])
    print(f"{args.case}: {len(steps)} steps, {n} F0 iterations; following an iteration with "
          f"at most {100 * args.fraction:g} % of the DOFs above the tolerance: {few} "
          f"({100 * few / max(n, 1):.0f} %); with at most {args.dofs} DOFs above: {very_few} "
          f"({100 * very_few / max(n, 1):.0f} %)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
