"""Symplectic-Euler MPM, the ground truth (docs/method.md §1–2).

One step is a pipeline of named stages:

    P2G (+ internal force) → grid update (+ walls) → G2P (F, x) → return mapping (F, h, τ)
    → domain check → migrate

The return mapping leaves each particle's Kirchhoff stress τ(Z(F)) in ``particles.tau`` (one
SVD per particle per step), which the next P2G uses; τ travels with its particle.

Grid update: ``v_i^{n+1} = (m_i v_i^n + Δt f_i)/m_i + Δt g`` on nodes with ``m_i > 0``.
Ghost contributions from P2G are summed with ``localToGlobal(ADD_VALUES)``; G2P reads ghosted
velocities from ``globalToLocal``. Every rank runs every stage (all are collective or local).
Time stepping: Δt must respect the CFL limit, or each step is split into stable substeps.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pnetsim import log
from pnetsim.config import Scene
from pnetsim.errors import SceneError
from pnetsim.integrators.base import ParticleGridStages


@nb.njit(cache=True)
def _momentum_to_velocity(m: np.ndarray, p: np.ndarray, dv: np.ndarray) -> None:
    """In place on flat node arrays: p_i ← p_i/m_i + Δt g where m_i > 0, else 0."""
    d = p.shape[1]
    for i in range(m.shape[0]):
        if m[i] > 0.0:
            inv = 1.0 / m[i]
            for c in range(d):
                p[i, c] = p[i, c] * inv + dv[c]
        else:
            for c in range(d):
                p[i, c] = 0.0


class ExplicitIntegrator(ParticleGridStages):
    """Advances ``self.particles`` by explicit MPM steps. Collective: ``step``."""

    #: It has no PETSc solver: every solver option of a run is unused.
    options_read = True
    late_option_prefixes = ()

    @classmethod
    def time_stepping(cls, scene: Scene) -> tuple[float, int]:
        """(Δt, substeps): Δt within the CFL limit C Δx / c (docs/method.md §2), or split."""
        dt, limit = scene.integrator.dt, scene.stable_dt()
        if dt <= limit * (1 + 1e-12):
            return dt, 1
        if scene.integrator.on_cfl_violation == "substep":
            return dt, math.ceil(dt / limit)
        raise SceneError(
            "integrator.dt",
            f"dt = {dt:g} s exceeds the explicit stability limit {limit:.4g} s "
            f"(CFL {scene.integrator.cfl:g} · Δx / c, c = {scene.wave_speed():.4g} m/s); "
            f'lower dt, set integrator.on_cfl_violation = "substep", or use '
            f'integrator.type = "implicit"',
        )

    # ------------------------------------------------------------------------------ stages
    def _grid_update(self, dt: float) -> None:
        """Momentum → velocity on active nodes, gravity, walls; inactive nodes get v = 0."""
        m = self._mass.getArray()
        v = self.grid.global_view(self._mom)
        _momentum_to_velocity(m, v.reshape(m.shape[0], self.grid.dim), dt * self.gravity)
        self.walls.apply(v)

    # ------------------------------------------------------------------------------ step
    def step(self, dt: float) -> None:
        """Advance by ``dt`` (within the limit ``time_stepping`` allows). Collective."""
        with log.stage(log.P2G):
            self._transfer(stress_scale=dt)
        with log.stage(log.GRID_UPDATE):
            self._grid_update(dt)
        with log.stage(log.G2P):
            self._g2p(dt)
            self._return_map()
        with log.stage(log.MIGRATION):
            self._check_domain(dt)
            self._migrate()
        self.step_index += 1
