"""Why Newton stalls on a stiff, yielding metal: curvature of the exact plastic energy vs inertia.

Runs the first implicit step(s) of a von Mises scene with ``energy = "condensed"`` (the exact
one-step potential W of the radial return, docs/method.md §4) and prints, at every Newton
iteration, what the per-particle Hessians ∂²W/∂F² look like before their PSD projection:

- ``plastic``: particles beyond the yield radius; ``flips``: how many changed side since the
  previous iteration (the kink of W at the surface);
- ``neg``: particles whose most negative eigenvalue is below −h, with h = ρΔx²/Δt² the inertia
  a grid-scale mode sees in F-space, and ``min eig`` the most negative one (Pa);
- ``F:`` the step's kinematics, A = F(v) Fⁿ⁻¹ − I = Δt∇v: the rotation angle |skew A| and
  |tr A| (50th/99th percentile, max) and |J − 1| = |det F/det Fⁿ − 1|. The linear update
  I + A is no rotation: a rotation by θ alone gives J − 1 = θ² (2D), so a turning, nearly
  incompressible particle must be compressed by tr A ≈ −θ² to keep its volume.

A projected Newton step drops that negative curvature; where it exceeds h the Newton matrix
is far from the true Hessian and Newton converges linearly at best. Usage::

    .venv/bin/python bench/condensed_curvature.py [--scene runs/metal2d_stiff.toml]
        [--material metal] [--dt DT] [--steps N] [PETSc options, e.g. -ksp_type preonly -pc_type lu]
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "runs/metal2d_stiff.toml"))
    parser.add_argument("--material", default="metal")
    parser.add_argument("--dt", type=float, help="implicit time step (default: the scene's)")
    parser.add_argument("--steps", type=int, default=1, help="steps to run (the last is probed)")
    args, petsc_args = parser.parse_known_args()
    import petsc4py

    petsc4py.init([sys.argv[0], "-snes_monitor", *petsc_args])
    import numpy as np

    from pnetsim.boundary import Walls
    from pnetsim.config import scene_from_dict
    from pnetsim.constitutive import SIGMA_MIN
    from pnetsim.constitutive.svd import svd
    from pnetsim.errors import SimulationError
    from pnetsim.integrators import ImplicitIntegrator
    from pnetsim.integrators.energy import CondensedEnergy
    from pnetsim.sampling import sample_particles
    from pnetsim.simulation import grid_for_scene

    path = Path(args.scene)
    data = tomllib.loads(path.read_text())
    data["materials"][args.material]["energy"] = "condensed"
    data["materials"][args.material].pop("mu_s", None)
    data["integrator"].update(type="implicit", max_cutbacks=0)
    data["integrator"].pop("tolerance", None)
    if args.dt is not None:
        data["integrator"]["dt"] = args.dt
    scene = scene_from_dict(data, base_dir=path.parent)
    dt = scene.integrator.dt
    model = scene.materials[args.material]
    h = model.rho * scene.domain.dx**2 / dt**2

    class Probe(CondensedEnergy):
        """CondensedEnergy that reports its unprojected Hessians each time SNES asks."""

        plastic_before: np.ndarray | None = None
        Fn: np.ndarray | None = None  # this material's F^n, set before each step

        def hessian(self, F: np.ndarray) -> np.ndarray:
            A = F @ np.linalg.inv(self.Fn) - np.eye(F.shape[1])
            skew = 0.5 * (A - np.swapaxes(A, 1, 2))
            theta = np.linalg.norm(skew, axis=(1, 2)) / np.sqrt(2.0)
            dJ = np.linalg.det(F) / np.linalg.det(self.Fn) - 1.0

            def pct(a: np.ndarray) -> str:
                q = np.percentile(np.abs(a), [50, 99, 100])
                return "/".join(f"{v:.2g}" for v in q)

            print(
                f"    F: |theta| {pct(theta)} rad  |tr A| {pct(np.trace(A, axis1=1, axis2=2))}"
                f"  |J-1| {pct(dJ)}",
                flush=True,
            )
            eps = np.log(np.maximum(np.abs(svd(F)[1]), SIGMA_MIN))
            s = np.linalg.norm(eps - eps.mean(axis=1, keepdims=True), axis=1)
            plastic = s > self.model._radial_constants(self.state)[0]
            before, self.plastic_before = self.plastic_before, plastic
            flips = "-" if before is None else str(int((plastic != before).sum()))
            w = np.linalg.eigvalsh(self.model.condensed_hessian(F, self.state, project=False))
            low = w.min(axis=1)
            print(
                f"    W: plastic {plastic.sum()}/{plastic.size}  flips {flips}  "
                f"neg {(low < -h).sum()}  min eig {low.min():.3g} Pa  (h = {h:.3g} Pa)",
                flush=True,
            )
            return super().hessian(F)

    grid = grid_for_scene(scene)
    particles, _ = sample_particles(scene, grid)
    walls = Walls(grid, scene.boundary, scene.domain.wall_cells)
    integ = ImplicitIntegrator.from_scene(scene, grid, particles, walls)
    index = scene.material_names.index(args.material)
    probe = integ.energies[index] = integ.potential.energies[index] = Probe(model)
    print(f"{path.name}: {args.material}, E = {model.E:g} Pa, dt = {dt:g} s, h = {h:.3g} Pa")
    try:
        for _ in range(args.steps):
            sl = dict(integ._material_groups())[index]
            probe.Fn = integ.particles.F[sl].copy()
            integ.step(dt)
        print(f"{args.steps} step(s) converged: {integ.stats['newton']} Newton iterations")
    except SimulationError as exc:
        print(f"failed: {exc}")
    integ.destroy()


if __name__ == "__main__":
    main()
