"""ns/particle of ``ElasticModel.energy_hessian`` (PSD-projected and raw), 2D and 3D, serial,
and of what a Newton iterate's energy evaluation costs: ``energy_density`` + ``first_piola``
(two passes) against ``energy_and_stress`` (one), where the model has it; and of F₀'s frame for a
PlasticityNet: pnetsim's compiled SVD against torch's batched ``torch.linalg.svd``.

Run: ``.venv/bin/python bench/hessian_bench.py [N]`` (default N = 20000). Deformation gradients
are ``R₁ exp(diag ε) R₂ᵀ`` with ε ~ N(0, 0.1²) per axis and a 5% volumetric squeeze, so a share
of the Hessians is indefinite and the projection does real work (its share is printed).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from pnetsim.constitutive import NeoHookean, NeoHookeanBorden, StVKHencky
from pnetsim.constitutive.svd import svd


def rotations(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    Q, R = np.linalg.qr(rng.standard_normal((n, d, d)))
    Q *= np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    Q[np.linalg.det(Q) < 0, :, 0] *= -1.0
    return Q


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
    torch.set_num_threads(1)
    reps = 7
    rng = np.random.default_rng(0)
    E, nu, rho = 1.0e5, 0.3, 1.0
    print(f"N = {n}, best of {reps}, serial numba, float64, CPU time per particle")
    for d in (2, 3):
        eps = rng.normal(0.0, 0.1, (n, d)) - 0.05 / d
        F = (rotations(rng, n, d) * np.exp(eps)[:, None, :]) @ rotations(rng, n, d).transpose(
            0, 2, 1
        )
        F = np.ascontiguousarray(F)
        out = np.empty((n, d * d, d * d))
        Ft = torch.from_numpy(F)
        for name, fn in (
            ("compiled", lambda F=F: svd(F)),
            ("torch.linalg", lambda Ft=Ft: torch.linalg.svd(Ft)),
        ):
            fn()
            best = min(_cpu_seconds(fn) for _ in range(reps))
            print(f"{d}D SVD, {name:12s} {best / n * 1e9:7.1f} ns")
        for m in (
            StVKHencky(E, nu, rho, d),
            NeoHookean(E, nu, rho, d),
            NeoHookeanBorden(E, nu, rho, d),
        ):
            row = []
            for project in (True, False):
                m.energy_hessian(F[:10], project, out[:10])  # compile / load cache
                best = np.inf
                for _ in range(reps):
                    t0 = time.process_time()
                    m.energy_hessian(F, project, out)
                    best = min(best, time.process_time() - t0)
                row.append(best / n * 1e9)
            lo = np.linalg.eigvalsh(m.energy_hessian(F[:2000], False))[:, 0]
            evaluations = {"psi + P": lambda m=m, F=F: (m.energy_density(F), m.first_piola(F))}
            if hasattr(m, "energy_and_stress"):
                evaluations["one pass"] = lambda m=m, F=F: m.energy_and_stress(F)
            timed = []
            for name, fn in evaluations.items():
                fn()
                best = min(_cpu_seconds(fn) for _ in range(reps))
                timed.append(f"{name} {best / n * 1e9:6.1f} ns")
            print(
                f"{d}D {m.elasticity:20s} projected {row[0]:7.1f} ns   raw {row[1]:7.1f} ns"
                f"   (indefinite: {np.mean(lo < 0) * 100:.0f}%)   energy: {', '.join(timed)}"
            )


def _cpu_seconds(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


if __name__ == "__main__":
    main()
