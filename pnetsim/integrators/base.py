"""What every integrator is to ``Simulation``, and the stages the integrators share.

``Integrator`` is the protocol ``Simulation`` drives (it names no integrator class):
``particles``, ``step(dt)``, ``grid_mass()``, ``progress_info()``, ``destroy()``, whether its
solvers have read their PETSc options (``options_read``), and a ``time_stepping(scene)`` class
method that owns the integrator's time-step limits.

``ParticleGridStages`` holds the shared stages: the P2G transfer of mass and momentum (with the
explicit internal force fused in when ``stress_scale = Δt``), the domain check, migration, and
the grouping of particles by material. Every rank runs every stage, with or without particles.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numba as nb
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from pnetsim.assembly import g2p, p2g
from pnetsim.boundary import Walls
from pnetsim.config import Scene
from pnetsim.constitutive.model import ConstitutiveModel
from pnetsim.errors import SimulationError
from pnetsim.grid import Grid
from pnetsim.migration import migrate
from pnetsim.particles import ParticleSet


class Integrator(Protocol):
    """What ``Simulation`` needs of a time integrator. Collective: ``step``."""

    particles: ParticleSet
    #: Steps taken since the run's start (substeps counted), for the messages that name one.
    step_index: int
    #: Prefixes of the PETSc options its solvers read only on rare paths (a retry), not by
    #: the time ``options_read`` is true.
    late_option_prefixes: tuple[str, ...]

    @property
    def options_read(self) -> bool:
        """Whether its solvers have read every PETSc option they take (but the late ones)."""
        ...

    @classmethod
    def time_stepping(cls, scene: Scene) -> tuple[float, int]:
        """(Δt, substeps per step) for the scene, or ``SceneError`` if Δt is not allowed."""
        ...

    def step(self, dt: float) -> None: ...

    def grid_mass(self) -> np.ndarray: ...

    def progress_info(self) -> str: ...

    def continue_from(self, previous: Integrator) -> None:
        """Take over the run-long record of the integrator this one replaces on a re-cut grid
        (its step count, counters, warnings given), so the run reads as one."""
        ...

    def destroy(self) -> None: ...


@nb.njit(cache=True)
def count_outside(x: np.ndarray, lo: float, hi: np.ndarray, ids: np.ndarray) -> tuple[int, int]:
    """(count, smallest id) of particles outside [lo, hi) on some axis, or not finite."""
    count, first = 0, np.iinfo(np.int64).max
    for q in range(x.shape[0]):
        for a in range(x.shape[1]):
            if not (x[q, a] >= lo and x[q, a] < hi[a]):  # NaN fails both comparisons
                count += 1
                first = min(first, ids[q])
                break
    return count, first


class ParticleGridStages:
    """Particles on a grid with walls and gravity, and the stages both integrators use."""

    def __init__(
        self,
        grid: Grid,
        particles: ParticleSet,
        models: Sequence[ConstitutiveModel],
        walls: Walls,
        gravity: Sequence[float],
    ) -> None:
        self.grid = grid
        self.particles = particles
        self.models = list(models)
        self.walls = walls
        self.gravity = np.asarray(gravity, dtype=float)
        self._mass_local = grid.create_local(scalar=True)
        self._mom_local = grid.create_local()
        self._mass = grid.create_global(scalar=True)
        self._mom = grid.create_global()
        self._vel_local = grid.create_local()
        self._ghost_origin = np.asarray(grid.ghosted.start, dtype=np.int64)
        self.step_index = 0
        self.migrated = 0
        self._sort_by_material()

    # ------------------------------------------------------------------------------ stages
    def _transfer(
        self,
        stress_scale: float,
        volume: tuple[PETSc.Vec, PETSc.Vec] | None = None,
        accel: tuple[np.ndarray, PETSc.Vec, PETSc.Vec] | None = None,
    ) -> None:
        """P2G: nodal mass and momentum (minus ``stress_scale`` · stress divergence), summed
        over ranks into the owned nodes; in the same pass, where given, the nodal volume into
        ``volume`` = (scalar local, scalar global vector) and the momentum Σ_q w_iq m_q a_q of a
        per-particle acceleration into ``accel`` = (a, local, global vector). Collective."""
        p, grid = self.particles, self.grid
        pairs = [
            (grid.scalar_da, self._mass_local, self._mass),
            (grid.da, self._mom_local, self._mom),
        ]  # (DMDA, local, global) of every field this pass splats
        if volume is not None:
            pairs.append((grid.scalar_da, *volume))
        if accel is not None:
            pairs.append((grid.da, *accel[1:]))
        for _, local, _ in pairs:
            local.zeroEntries()
        p2g(
            p.x,
            p.v,
            p.C,
            p.mass,
            p.vol0,
            p.tau,
            stress_scale,
            grid.inv_dx,
            self._ghost_origin,
            grid.local_view(self._mass_local, 1),
            grid.local_view(self._mom_local),
            None if volume is None else grid.local_view(volume[0], 1),
            None if accel is None else accel[0],
            None if accel is None else grid.local_view(accel[1]),
        )
        for da, loc, glob in pairs:
            glob.zeroEntries()
            da.localToGlobal(loc, glob, addv=PETSc.InsertMode.ADD)

    def _g2p(self, dt: float, accel: PETSc.Vec | None = None) -> None:
        """G2P from the grid velocities left in ``self._mom``: v, C, F ← (I + Δt ∇v) F, x; and,
        where ``accel`` (a local vector) is given, ``particles.accel`` ← Σ_i w_iq accel_i at
        the old positions, in the same pass."""
        p, grid = self.particles, self.grid
        grid.da.globalToLocal(self._mom, self._vel_local, addv=PETSc.InsertMode.INSERT)
        g2p(
            grid.local_view(self._vel_local),
            grid.inv_dx,
            self._ghost_origin,
            dt,
            p.x,
            p.v,
            p.C,
            p.F,
            None if accel is None else grid.local_view(accel),
            None if accel is None else p.accel,
        )

    def _return_map(self) -> None:
        """F^E ← Z(F^E) and the hardening update; τ(Z(F)) left in ``particles.tau``."""
        p = self.particles
        for i, sl in self._material_groups():
            self.models[i].return_map(p.F[sl], p.state[sl], tau_out=p.tau[sl])

    def _check_domain(self, dt: float) -> None:
        """Collective: every particle still has its whole stencil on the grid, no NaN."""
        grid, x = self.grid, self.particles.x
        hi = np.asarray(grid.size) - 0.5 * grid.dx
        n_local, first_local = count_outside(x, 0.5 * grid.dx, hi, self.particles.id)
        n_bad = grid.comm.allreduce(n_local, op=MPI.SUM)  # the one collective of the good case
        if n_bad == 0:
            return
        first = grid.comm.allreduce(int(first_local), op=MPI.MIN)
        where = grid.comm.allgather(
            x[self.particles.id == first][0].tolist()
            if (self.particles.id == first).any()
            else None
        )
        pos = next(w for w in where if w is not None)
        what = "has a NaN position" if not np.all(np.isfinite(pos)) else f"is at {pos}"
        raise SimulationError(
            f"step {self.step_index + 1}: {n_bad} particle(s) left the grid "
            f"(particle {first} {what}; "
            f"the grid spans [0, {list(grid.size)}] and stencils need {grid.dx / 2:g} of margin). "
            f"The walls could not hold them: lower the time step (dt = {dt:g}) or check the scene."
        )

    def _migrate(self) -> None:
        self.particles, moved = migrate(self.particles, self.grid)
        self.migrated += moved
        if moved:
            self._sort_by_material()

    # ------------------------------------------------------------------------------ helpers
    def _sort_by_material(self) -> None:
        """Keep particles grouped by material so each model works on contiguous views."""
        mat = self.particles.material
        if len(self.models) > 1 and np.any(mat[1:] < mat[:-1]):
            self.particles = self.particles.take(np.argsort(mat, kind="stable"))

    def _material_groups(self) -> list[tuple[int, slice]]:
        """(material index, slice of this rank's particles) for every material."""
        if len(self.models) == 1:
            return [(0, slice(None))]
        bounds = np.searchsorted(self.particles.material, np.arange(len(self.models) + 1))
        return [(i, slice(bounds[i], bounds[i + 1])) for i in range(len(self.models))]

    # ------------------------------------------------------------------------------ protocol
    @classmethod
    def from_scene(cls, scene: Scene, grid: Grid, particles: ParticleSet, walls: Walls):
        """The integrator for ``scene``'s materials and gravity."""
        models = [scene.materials[name] for name in scene.material_names]
        return cls(grid, particles, models, walls, scene.integrator.gravity)

    def grid_mass(self) -> np.ndarray:
        """The owned block of the last P2G's nodal masses (view, ``[(z,) y, x]``)."""
        return self.grid.global_view(self._mass, 1)

    def progress_info(self) -> str:
        return ""

    def continue_from(self, previous: ParticleGridStages) -> None:
        self.step_index = previous.step_index

    def destroy(self) -> None:
        for vec in (self._mass_local, self._mom_local, self._vel_local, self._mass, self._mom):
            vec.destroy()
