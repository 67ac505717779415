#!/usr/bin/env python
"""How well can *any* energy fit G(F) around one F₀? A lower bound on PlasticityNet's error.

    .venv/bin/python train/integrability.py --scene runs/sand2d.toml --material sand [--box 0.1]

G(F) = τ(Z(F)) F⁻ᵀ is not a gradient field where the material yields (its Jacobian is not
symmetric), so no energy Ψ(·, F₀) — the network's for a fixed F₀ included — reproduces it in a
whole neighbourhood of F₀: the curl part is left over. For each of ``--points`` random F₀ (drawn
as in training) this script fits, by weighted least squares, the gradient of the best polynomial
energy of degree ``--degree`` in the entries of F̃ − Σ₀ (F in F₀'s principal frame) to G on
``--per-point`` samples F in the box, and prints the relative error ``‖∇Ψ − G‖ / max(‖G‖,
1e-2 μ)`` of that fit (median, p90, p99) for several box sizes. The polynomial class is rich
(degree 4: 70 terms in 2D), so what remains is mostly the curl of G; a trained network cannot
beat it by much at the same box. ``--tangent N`` also prints, on N training pairs, the error of
the best symmetric tangent sym(DG) against DG (DG by central differences): no energy's Hessian
does better, whatever the training.
"""

from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np

from pnetsim.errors import PnetsimError
from pnetsim.nn.ranges import default_ranges
from pnetsim.nn.training import STRESS_FLOOR, scene_material, small_rotations


def monomial_gradients(a: np.ndarray, degree: int) -> np.ndarray:
    """(M, k, n_terms): ∂/∂a_i of every monomial of degree 1..degree in a (M, k)."""
    m, k = a.shape
    exps = [
        e
        for deg in range(1, degree + 1)
        for e in itertools.product(range(deg + 1), repeat=k)
        if sum(e) == deg
    ]
    out = np.zeros((m, k, len(exps)))
    for j, e in enumerate(exps):
        for i in range(k):
            if e[i] == 0:
                continue
            f = np.full(m, float(e[i]))
            for q in range(k):
                p = e[q] - (1 if q == i else 0)
                if p:
                    f = f * a[:, q] ** p
            out[:, i, j] = f
    return out


def bound(material, box: float, points: int, per_point: int, degree: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = material.dim
    r = default_ranges(material)
    lo, hi = r.log_stretch
    errs = []
    for _ in range(points):
        l0 = rng.uniform(lo, hi, d)
        h0 = material.initial_state(1)
        for name, (a, b) in r.hardening.items():
            from pnetsim.constitutive.model import STATE_FIELDS

            h0[0, STATE_FIELDS.index(name)] = rng.uniform(a, b)
        # work in F0's frame (G is isotropic, so the frame's rotation changes nothing)
        stretch = np.exp(l0 + rng.uniform(-box, box, (per_point, d)))
        Ua = small_rotations(rng, per_point, d, box)
        Vb = small_rotations(rng, per_point, d, box)
        F = (Ua * stretch[:, None, :]) @ Vb.transpose(0, 2, 1)
        h = np.repeat(h0, per_point, axis=0)
        G = material.target_stress(F, h).reshape(per_point, d * d)
        a = (F - np.diag(np.exp(l0))).reshape(per_point, d * d) / box
        B = monomial_gradients(a, degree) / box  # ∂/∂F = (1/box) ∂/∂a
        w = 1.0 / np.maximum(np.linalg.norm(G, axis=1), STRESS_FLOOR * material.mu)
        A = (B * w[:, None, None]).reshape(-1, B.shape[2])
        y = (G * w[:, None]).reshape(-1)
        coef, *_ = np.linalg.lstsq(A, y, rcond=None)
        fit = np.einsum("mkj,j->mk", B, coef)
        errs.append(np.linalg.norm(fit - G, axis=1) * w)
    return np.concatenate(errs)


def tangent_bound(material, n: int, seed: int) -> np.ndarray:
    """‖skew(DG) ω‖ / max(‖DG ω‖, 0.1 μ) for random unit ω on n training pairs: the error of the
    best symmetric tangent (sym DG), i.e. of any energy's ∂²Ψ/∂F², against DG."""
    from pnetsim.nn.training import FD_STEP, TANGENT_FLOOR, sample

    r = default_ranges(material)
    rng = np.random.default_rng(seed)
    data = sample(material, r, n, rng)
    d = material.dim
    m = data.F.shape[0]
    DG = np.empty((m, d * d, d * d))
    for k in range(d * d):
        E = np.zeros((m, d * d))
        E[:, k] = FD_STEP
        E = E.reshape(m, d, d)
        Gp = material.target_stress(data.F + E, data.h).reshape(m, d * d)
        Gm = material.target_stress(data.F - E, data.h).reshape(m, d * d)
        DG[:, :, k] = (Gp - Gm) / (2.0 * FD_STEP)
    w = rng.normal(size=(m, d * d))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    skew = 0.5 * (DG - DG.transpose(0, 2, 1))
    num = np.linalg.norm(np.einsum("nij,nj->ni", skew, w), axis=1)
    den = np.maximum(
        np.linalg.norm(np.einsum("nij,nj->ni", DG, w), axis=1), TANGENT_FLOOR * material.mu
    )
    return num / den


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scene", required=True)
    p.add_argument("--material", required=True)
    p.add_argument("--boxes", type=float, nargs="*", default=[0.01, 0.03, 0.1, 0.2])
    p.add_argument("--points", type=int, default=40)
    p.add_argument("--per-point", type=int, default=600)
    p.add_argument("--degree", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tangent", type=int, default=0, metavar="N", help="also the tangent bound")
    args = p.parse_args(argv)
    try:
        m, _ = scene_material(args.scene, args.material)
    except PnetsimError as exc:
        p.error(str(exc))
    print(f"{args.scene} [{args.material}]: best degree-{args.degree} polynomial energy per F0")
    for box in args.boxes:
        e = bound(m, box, args.points, args.per_point, args.degree, args.seed)
        print(
            f"  box ±{box:<5}: relative stress error median {np.median(e):.2e}  "
            f"p90 {np.quantile(e, 0.9):.2e}  p99 {np.quantile(e, 0.99):.2e}",
            flush=True,
        )
    if args.tangent:
        t = tangent_bound(m, args.tangent, args.seed)
        print(
            f"  tangent: best symmetric tangent (sym DG) vs DG along random directions, training "
            f"box: median {np.median(t):.2e}  p90 {np.quantile(t, 0.9):.2e}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
