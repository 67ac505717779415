"""One-off: the implicit step with the Cayley F update F = (I − A/2)⁻¹(I + A/2) Fⁿ, A = Δt∇v.

Exact for rotations (A skew ⇒ a rotation) and, in 2D, volume-preserving for tr A = 0, where the
linear update (I + A) Fⁿ adds volume θ² to a turning particle. Chain rule, per particle, with
K = (I − A/2)⁻¹, C = K (I + A/2), S = (C + I) Fⁿ:

    dF = ½ K dA S,   ∂Ψ/∂A = ½ Kᵀ P Sᵀ,
    ∂²Ψ/∂A² = JᵀHJ + ¼ (Q_cb K_da + Q_ad K_bc),  Q = Kᵀ P Sᵀ,  J[(ij),(ab)] = ½ K_ia S_bj,

then projected to PSD (A-space), handed to the operator and the matrix with Fⁿ = I (the
potential's ``_stress_pair`` and ``_newton_blocks``). Usage::

    .venv/bin/python bench/cayley_trial.py [--scene S] [--dt DT] [--steps N] [--linear]
        [--energy condensed|elastic] [PETSc options]
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "runs/metal2d_stiff.toml"))
    parser.add_argument("--material", default="metal")
    parser.add_argument("--energy", default="condensed")
    parser.add_argument("--dt", type=float)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--linear", action="store_true", help="the linear update, for reference")
    args, petsc_args = parser.parse_known_args()
    import petsc4py

    petsc4py.init([sys.argv[0], *petsc_args])
    import numpy as np

    from pnetsim.boundary import Walls
    from pnetsim.config import scene_from_dict
    from pnetsim.errors import SimulationError
    from pnetsim.integrators import ImplicitIntegrator
    from pnetsim.integrators.energy import CondensedEnergy, ElasticEnergy, project_spd
    from pnetsim.integrators.potential import IncrementalPotential
    from pnetsim.sampling import sample_particles
    from pnetsim.simulation import grid_for_scene

    path = Path(args.scene)
    data = tomllib.loads(path.read_text())
    data["materials"][args.material]["energy"] = args.energy
    if args.energy == "condensed":
        data["materials"][args.material].pop("mu_s", None)
        data["integrator"].pop("tolerance", None)
    data["integrator"].update(type="implicit", max_cutbacks=0)
    if args.dt is not None:
        data["integrator"]["dt"] = args.dt
    scene = scene_from_dict(data, base_dir=path.parent)
    dt = scene.integrator.dt

    def unprojected(energy, F):
        if isinstance(energy, CondensedEnergy):
            return energy.model.condensed_hessian(F, energy.state, project=False)
        if isinstance(energy, ElasticEnergy):
            return energy.model.energy_hessian(F, project=False)
        return energy.hessian(F)  # relaxed: its own (projected) one

    class Cayley(IncrementalPotential):
        def deform(self, X):
            Flin = super().deform(X)
            if getattr(self, "_cay_for", None) is self._cached:
                return self.Fc
            Fn = self.p.F
            d = Fn.shape[1]
            eye = np.eye(d)
            A = Flin @ np.linalg.inv(Fn) - eye
            K = np.linalg.inv(eye - 0.5 * A)
            C = K @ (eye + 0.5 * A)
            self.K, self.S = K, (C + eye) @ Fn
            self.Fc = C @ Fn
            self._cay_for = self._cached
            return self.Fc

        def _stress_pair(self):
            """(∂Ψ/∂A, I): the scatter then carries ∂Ψ/∂A itself."""
            Pa = 0.5 * np.swapaxes(self.K, 1, 2) @ self.P @ np.swapaxes(self.S, 1, 2)
            return np.ascontiguousarray(Pa), identities(Pa.shape)

        def _newton_blocks(self, X):
            """(∂²Ψ/∂A², projected, I): the chain rule and its geometric term."""
            F = self.deform(X)
            self.evaluate(X)
            n, d = F.shape[0], F.shape[1]
            H = np.empty((n, d * d, d * d))
            for i, sl in self.groups:
                H[sl] = unprojected(self.energies[i], F[sl])
            K, S = self.K, self.S
            Jq = 0.5 * np.einsum("nia,nbj->nijab", K, S).reshape(n, d * d, d * d)
            Ha = np.swapaxes(Jq, 1, 2) @ H @ Jq
            Q = np.swapaxes(K, 1, 2) @ self.P @ np.swapaxes(S, 1, 2)
            geo = 0.25 * (np.einsum("ncb,nda->nabcd", Q, K) + np.einsum("nad,nbc->nabcd", Q, K))
            Ha += geo.reshape(n, d * d, d * d)
            return np.ascontiguousarray(project_spd(Ha)), identities(F.shape)

    def identities(shape):
        return np.broadcast_to(np.eye(shape[1]), shape).copy()

    grid = grid_for_scene(scene)
    particles, _ = sample_particles(scene, grid)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    integ = ImplicitIntegrator.from_scene(scene, grid, particles, walls)
    if not args.linear:
        pot = integ.potential
        pot.__class__ = Cayley
        g2p = integ._g2p

        def cayley_g2p(dt_, accel=None):
            Fn = integ.particles.F.copy()
            g2p(dt_, accel)
            F = integ.particles.F
            eye = np.eye(F.shape[1])
            A = F @ np.linalg.inv(Fn) - eye
            F[:] = np.linalg.inv(eye - 0.5 * A) @ (eye + 0.5 * A) @ Fn

        integ._g2p = cayley_g2p
    model = scene.materials[args.material]
    initial = np.zeros((1, particles.state.shape[1]))
    radius = model._radial_constants(initial)[0][0]  # von Mises: the initial yield radius
    print(
        f"{path.name}: {'linear' if args.linear else 'Cayley'} F update, energy {args.energy}, "
        f"dt = {dt:g} s, {particles.x.shape[0]} particles; {args.material}: yield radius "
        f"{radius:.2g} in log strain",
        flush=True,
    )
    t0 = time.perf_counter()
    done = 0
    try:
        for _ in range(args.steps):
            n0 = integ.stats["newton"]
            ts = time.perf_counter()
            integ.step(dt)
            done += 1
            vmax = np.abs(integ.particles.v).max()
            print(
                f"step {done}: {integ.stats['newton'] - n0} Newton, "
                f"{time.perf_counter() - ts:.2f} s, max|v| {vmax:.3g}",
                flush=True,
            )
    except SimulationError as exc:
        print(f"failed: {exc}")
    print(
        f"{done} step(s): {integ.stats['newton']} Newton, {integ.stats['ksp']} KSP, "
        f"cutbacks {integ.stats['cutbacks']}, {time.perf_counter() - t0:.1f} s"
    )
    integ.destroy()


if __name__ == "__main__":
    main()
