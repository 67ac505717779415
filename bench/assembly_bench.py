#!/usr/bin/env python
"""What the implicit step's assembly kernels cost, on one rank, for one bench case.

    .venv/bin/python bench/assembly_bench.py [--case snow3d] [--repeat 3]

After one implicit step of the case (NN = ψ), so that its active system exists (its matrix
pattern built even where the step was matrix-free), it times
(median of ``--repeat``): a matrix-pattern rebuild (``ActiveSystem._build_matrix``, what a
moving body pays every step); PETSc's COO preallocation of the same entries in the row order
pnetsim uses and in pair-major order (each node pair's d×d block together, the order before
this stop); the particles' stencils of a step (``ParticleStencils``: in 2D their table),
the gather of F(v) and the scatter of stresses (µs per particle); one Hessian
accumulation into the COO values; where the case's Newton matrix is matrix-free, the operator's
set-up per Newton matrix, one product H x and its diagonal.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="snow3d")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    from mpi4py import MPI
    from petsc4py import PETSc

    from pnetsim.assembly.deformation import ParticleStencils
    from pnetsim.assembly.hessian import accumulate_hessian
    from pnetsim.bench_implicit import elastic_case, median_seconds

    integ, scene, n = elastic_case(args.case, MPI.COMM_SELF)
    dt = scene.integrator.dt
    grid = integ.grid
    integ.step(dt)
    sys_, d = integ.system, grid.dim
    sys_.matrix()  # the pattern, also where the solve was matrix-free
    n_local, n_global = sys_.n_local * d, sys_.n_nodes * d
    entries = sys_.n_pairs * d * d

    rebuild = median_seconds(sys_._build_matrix, args.repeat, warmup=False)

    # The same entries in both orders: row order (pnetsim) and pair-major.
    pair_slot = np.repeat(np.arange(sys_.run_start.shape[0] - 1), np.diff(sys_.run_start))
    comp = np.arange(d)
    pair_rows = sys_.slot_global[pair_slot][:, None, None] * d + comp[None, :, None]
    pair_cols = sys_.slot_global[sys_.pj][:, None, None] * d + comp[None, None, :]
    shape = (sys_.n_pairs, d, d)
    orders = {
        "pair-major": (
            np.broadcast_to(pair_rows, shape).ravel().astype(PETSc.IntType),
            np.broadcast_to(pair_cols, shape).ravel().astype(PETSc.IntType),
        )
    }
    key = np.lexsort((orders["pair-major"][1], orders["pair-major"][0]))
    orders["row order"] = (orders["pair-major"][0][key], orders["pair-major"][1][key])

    def preallocate(rows, cols):
        mat = PETSc.Mat().create(comm=MPI.COMM_SELF)
        mat.setSizes(((n_local, n_global), (n_local, n_global)), bsize=d)
        mat.setType(PETSc.Mat.Type.AIJ)
        mat.setPreallocationCOO(rows, cols)
        mat.destroy()

    coo = {
        k: median_seconds(lambda r=r, c=c: preallocate(r, c), args.repeat, warmup=False)
        for k, (r, c) in orders.items()
    }

    p = integ.particles
    rng = np.random.default_rng(0)
    u = rng.standard_normal((sys_.slot_global.shape[0], d))  # the slots
    light = rng.standard_normal((sys_.node_slot.shape[0], d))  # the ghosted block
    F = np.empty_like(p.F)
    tabulate = median_seconds(
        lambda: ParticleStencils(
            p.x, grid.inv_dx, sys_.origin, sys_.strides, sys_.node_slot, light
        ),
        args.repeat,
        warmup=False,
    )
    st = ParticleStencils(p.x, grid.inv_dx, sys_.origin, sys_.strides, sys_.node_slot, light)
    gather = median_seconds(lambda: st.gather(u, dt, p.F, F), args.repeat, warmup=False)
    f = np.zeros_like(u)
    scatter = median_seconds(lambda: st.scatter(F, p.F, p.vol0, dt, f), args.repeat, warmup=False)
    H = np.zeros((len(p), d * d, d * d))
    H[:, range(d * d), range(d * d)] = 1.0
    accumulate = median_seconds(
        lambda: accumulate_hessian(
            H, p.F, p.vol0, dt, p.x, grid.inv_dx, sys_.origin, sys_.strides, sys_.node_slot,
            sys_.pair_local, sys_.run_start, sys_.values,
        ),
        args.repeat,
        warmup=False,
    )  # fmt: skip
    print(
        f"{args.case}: {n} particles, {sys_.n_nodes} active nodes, {sys_.n_pairs} node pairs, "
        f"{entries} matrix entries (1 rank, median of {args.repeat})"
    )
    print(f"  pattern rebuild                      {rebuild:8.3f} s")
    for k, t in coo.items():
        print(f"  COO preallocation, {k:<17} {t:8.3f} s")
    print(f"  stencils of a step                   {tabulate * 1e6 / n:8.3f} µs per particle")
    print(f"  gather F(v)                          {gather * 1e6 / n:8.3f} µs per particle")
    print(f"  scatter stresses                     {scatter * 1e6 / n:8.3f} µs per particle")
    print(f"  Hessian accumulation                 {accumulate * 1e6 / n:8.3f} µs per particle")
    op = integ._operator
    if op is not None:  # a matrix-free case: its Newton matrix as the operator CG applies
        pot = integ.potential
        H = np.empty((len(p), d * d, d * d))
        for i, sl in pot.groups:
            H[sl] = pot.energies[i].hessian(pot.F[sl])
        fixed = pot.fixed
        prepare = median_seconds(
            lambda: op.set_particles(H, p.F, p.vol0, dt, st, fixed), args.repeat, warmup=False
        )
        X, Y = sys_.create_vec(), sys_.create_vec()
        X.setRandom()
        product = median_seconds(lambda: op.mult(op.mat, X, Y), args.repeat, warmup=False)
        diagonal = median_seconds(lambda: op.getDiagonal(op.mat, Y), args.repeat, warmup=False)
        print(f"  operator set-up, per Newton matrix   {prepare * 1e6 / n:8.3f} µs per particle")
        print(f"  operator product H x                 {product * 1e6 / n:8.3f} µs per particle")
        print(f"  operator diagonal (Jacobi's)         {diagonal * 1e6 / n:8.3f} µs per particle")
    integ.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
