#!/usr/bin/env python
"""How one material's particles move, frame by frame, in one or more runs.

    .venv/bin/python runs/validation/body_motion.py out/experiments/metal2d_stiff/explicit_4e-07 \\
        out/experiments/metal2d_stiff/implicit_elastic_1e-02 --material ball

For each run directory (its ``particles.h5``) and frame it prints the time, the mean velocity
of the material's particles (the body's momentum over its mass when they weigh alike) and the
lowest and highest coordinate along the last axis (a ball's bottom, a bar's top): whether a body
stops, sinks or bounces, which a grid-mass IoU (``pnetsim compare``) only shows as a number.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pnetsim.analysis.runfile import Run


def motion(path: Path, material: str) -> list[tuple[float, np.ndarray, float, float]]:
    """(time, mean velocity, min and max of the last coordinate) per frame of ``material``."""
    run = Run.open(path)
    names = [str(n) for n in np.atleast_1d(run.attrs["materials"])]
    if material not in names:
        raise SystemExit(f"{path}: no material {material!r}; materials are {', '.join(names)}")
    index = names.index(material)
    rows = []
    for frame, _, _ in run.frames:
        data = run.frame(frame, fields=("x", "v", "material"))
        mine = data["material"] == index
        height = data["x"][mine, -1]
        rows.append((data["time"], data["v"][mine].mean(axis=0), height.min(), height.max()))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--material", required=True)
    args = ap.parse_args()
    for run in args.runs:
        print(f"{run}: material {args.material!r}")
        print(f"{'t s':>9}  {'mean v (m/s)':<24}{'min x_last':>11}{'max x_last':>11}")
        for t, v, lo, hi in motion(run, args.material):
            print(f"{t:>9.4g}  {' '.join(f'{c:+.3f}' for c in v):<24}{lo:>11.4f}{hi:>11.4f}")


if __name__ == "__main__":
    main()
