"""The incremental potential of one implicit step and its SNES callbacks (docs/method.md §3).

    E(v) = ½ Σ_i m_i |v_i − v*_i|² + Σ_q V⁰_q Ψ_q(F_q(v)),   v*_i = v_i^n + Δt g,
    ∇_{v_i} E = m_i (v_i − v*_i) + Δt Σ_q V⁰_q ∂Ψ_q/∂F (F^n_q)ᵀ ∇w_iq,
    ∇²E = M + Δt² Σ_q V⁰_q B_qᵀ (∂²Ψ_q/∂F²)₊ B_q        (( · )₊: SPD projection)

over the active DOFs (``assembly.system.ActiveSystem``). Constrained components are held at 0:
their gradient entries are zero and their matrix rows identity. ``IncrementalPotential`` is the
application context of the SNES (petsc4py's ``bratu3d`` pattern): it owns the work vectors and
its bound methods have PETSc's callback signatures. Every callback is collective.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from pnetsim import log
from pnetsim.assembly.deformation import ParticleStencils
from pnetsim.assembly.operator import HessianOperator
from pnetsim.assembly.system import ActiveSystem
from pnetsim.errors import OptionsError
from pnetsim.grid import Grid
from pnetsim.particles import ParticleSet


class IncrementalPotential:
    """E(v) for the particles of one step; ``energies[i]`` serves material ``i``."""

    def __init__(self, grid: Grid, system: ActiveSystem, energies: Sequence) -> None:
        self.grid, self.system, self.energies = grid, system, list(energies)
        # the light nodes' prescribed velocities on the ghosted block (zero elsewhere), set once
        # per step; the trial velocities themselves go through the system's slots
        self._light_global = grid.create_global()
        self._light_local = grid.create_local()
        self._cached: np.ndarray | None = None
        self._evaluated_for: np.ndarray | None = None  # the cached x ``psi``, ``P`` belong to
        self._reaction_for: np.ndarray | None = None  # the cached x ``reaction`` belongs to
        self.evaluations = {"objective": 0, "gradient": 0, "hessian": 0}
        #: Summed over expansion points (local): particles of relaxed energies whose F₀ the
        #: return mapping moves (where a network runs), and all particles of relaxed energies.
        self.yielding = {"yielding": 0, "relaxed": 0}
        #: Assemble the Hessian once per step (and after an active-set change) and keep it:
        #: an unchanged matrix also keeps its preconditioner (PETSc skips PCSetUp).
        self.lag_per_step = False
        self._assembled_into: int | None = None  # the handle of the matrix H is in
        #: ``assembly.operator.HessianOperator`` of a matrix-free solve, if any.
        self.operator: HessianOperator | None = None

    # ------------------------------------------------------------------------ set-up
    def begin(
        self,
        particles: ParticleSet,
        groups: list[tuple[int, slice]],
        dt: float,
        v_star: np.ndarray,
        fixed: np.ndarray,
        v_light: np.ndarray | None = None,
    ) -> None:
        """Freeze the step's data: particles (F^n = ``particles.F``), Δt, v*, constraints,
        and the prescribed velocities of the light nodes (``ActiveSystem.to_grid``)."""
        self.p, self.groups, self.dt = particles, groups, dt
        self.v_star = v_star
        self.mass = self.system.dof_mass
        self.F = np.empty_like(particles.F)
        self.psi = np.empty(particles.F.shape[0])
        self.P = np.empty_like(particles.F)
        for i, sl in groups:
            self.energies[i].begin(particles.state[sl])
        sys, d = self.system, self.grid.dim
        sys.to_grid(np.zeros(sys.n_local * d), self._light_global, v_light)
        self.grid.da.globalToLocal(self._light_global, self._light_local)
        self._light = self._light_local.getArray(readonly=True).reshape(-1, d)
        self.stencils = ParticleStencils(
            particles.x, self.grid.inv_dx, sys.origin, sys.strides, sys.node_slot, self._light
        )
        self.set_fixed(fixed)

    def set_fixed(self, fixed: np.ndarray) -> None:
        """Constrained active DOFs (bool, active layout); collective (ghost flags)."""
        self.fixed = fixed
        self._fixed_slots = self.system.slot_fixed(fixed.reshape(-1, self.grid.dim))
        self._cached = self._evaluated_for = self._reaction_for = None
        self._assembled_into = None

    # ------------------------------------------------------------------------ particles
    def deform(self, X: PETSc.Vec) -> np.ndarray:
        """F_q(v) for the velocities in ``X`` (cached for the last ``X``). Collective."""
        x = X.getArray(readonly=True)
        same = self._cached is not None and np.array_equal(self._cached, x)
        if self.grid.comm.allreduce(same, op=MPI.LAND):  # every rank decides alike
            return self.F
        self.stencils.gather(self.system.slots().to_slots(X), self.dt, self.p.F, self.F)
        self._cached = x.copy()
        return self.F

    def expand(self, F0: np.ndarray) -> None:
        """Move every relaxed energy's expansion point to ``F0`` (h from Z(F₀))."""
        for i, sl in self.groups:
            energy = self.energies[i]
            energy.expand(F0[sl], self.p.state[sl])
            if energy.relaxed:
                self.yielding["yielding"] += energy.yielding
                self.yielding["relaxed"] += F0[sl].shape[0]
        self._evaluated_for = self._reaction_for = None  # the energy changed

    def evaluate(self, X: PETSc.Vec) -> None:
        """``psi``, ``P`` ← Ψ_q, ∂Ψ/∂F_q at F(X): one pass serves both E and ∇E (SNES asks for
        both at every iterate), kept while ``X`` and the energy stay. Collective."""
        F = self.deform(X)
        if self._evaluated_for is not None and self._evaluated_for is self._cached:
            return
        for i, sl in self.groups:
            self.energies[i].evaluate(F[sl], out=(self.psi[sl], self.P[sl]))
        self._evaluated_for = self._cached

    # ------------------------------------------------------------------------ callbacks
    def objective(self, snes: PETSc.SNES, X: PETSc.Vec) -> float:
        with log.stage(log.ENERGY):
            self.evaluate(X)
            local = float(np.dot(self.p.vol0, self.psi))
            dv = X.getArray(readonly=True) - self.v_star
            dv[self.fixed] = 0.0
            local += 0.5 * float(np.dot(self.mass * dv, dv))
            self.evaluations["objective"] += 1
            return self.grid.comm.allreduce(local, op=MPI.SUM)

    def gradient(self, snes: PETSc.SNES | None, X: PETSc.Vec, G: PETSc.Vec) -> None:
        """G ← ∇E(X); ``self.reaction`` keeps the unconstrained gradient (wall reactions)."""
        with log.stage(log.ENERGY):
            self.evaluate(X)
            P, Fn = self._stress_pair()
            slots = self.system.slots()
            self.stencils.scatter(P, Fn, self.p.vol0, self.dt, slots.contributions())
            slots.add_into(G)
            g = G.getArray()
            g += self.mass * (X.getArray(readonly=True) - self.v_star)
            self.reaction = g.copy()
            self._reaction_for = self._cached
            g[self.fixed] = 0.0
            self.evaluations["gradient"] += 1

    def reaction_at(self, X: PETSc.Vec, G: PETSc.Vec) -> np.ndarray:
        """The unconstrained ∇E at ``X``: the last gradient evaluation's when it was at ``X``
        with the current energy (SNES ends with one at its solution), else a new one into
        ``G``. Collective."""
        self.deform(X)  # keeps the cache, on every rank alike, when X is unchanged
        if self._reaction_for is None or self._reaction_for is not self._cached:
            self.gradient(None, X, G)
        return self.reaction

    def hessian(self, snes: PETSc.SNES, X: PETSc.Vec, J: PETSc.Mat, P: PETSc.Mat) -> None:
        """A_q = ∂²Ψ/∂F²₊ per particle, handed to the operator (``operator``, a Python ``J``
        or ``P``) and accumulated into an AIJ ``P`` (the system's matrix)."""
        if self.lag_per_step and self._assembled_into == P.handle:
            return
        self._check_own(P)
        self._assembled_into = P.handle
        with log.stage(log.ASSEMBLY):
            H, Fn = self._newton_blocks(X)
            if self.operator is not None:
                self.operator.set_particles(H, Fn, self.p.vol0, self.dt, self.stencils, self.fixed)
                # a new state for PETSc: the preconditioner (Jacobi's diagonal) is rebuilt from
                # these A_q, not kept from an earlier matrix on the same numbering
                self.operator.mat.assemble()
            if P.getType() != PETSc.Mat.Type.PYTHON:
                self.system.assemble(H, Fn, self.p.vol0, self.dt, self.p.x, self._fixed_slots)
            if J != P and J.getType() != PETSc.Mat.Type.PYTHON:
                J.assemble()  # -snes_mf_operator
            self.evaluations["hessian"] += 1

    def _check_own(self, P: PETSc.Mat) -> None:
        """``P`` must be a matrix pnetsim made (the operator's, or the system's AIJ): a SNES that
        PETSc made around pnetsim's (a nonlinear preconditioner's, FAS's levels) hands its own,
        which pnetsim cannot fill. Raised inside the callback, it becomes the step's error."""
        ours = [m.handle for m in (self.operator and self.operator.mat, self.system.mat) if m]
        if P.handle not in ours:
            raise OptionsError(
                f"the Newton matrix callback was handed a {P.getType()} matrix pnetsim did not "
                f"create (a SNES that PETSc builds around pnetsim's, such as fas among "
                f"-snes_composite_sneses, makes its own): pnetsim fills only the matrices it "
                f"hands SNES; solve with newtonls or qn"
            )

    # ------------------------------------------------------------------------ kinematics
    # What the scatter and the assembly see of F(v) = (I + A) Fⁿ, A = Δt Σ_i v_i ⊗ ∇w_i: the
    # per-particle stress or blocks with respect to F, and the Fⁿ that carries them to A.
    # A subclass with another F update returns its own pair (bench/cayley_trial.py).
    def _stress_pair(self) -> tuple[np.ndarray, np.ndarray]:
        """(∂Ψ/∂F of the last evaluation, Fⁿ): ∂Ψ/∂A = ∂Ψ/∂F Fⁿᵀ."""
        return self.P, self.p.F

    def _newton_blocks(self, X: PETSc.Vec) -> tuple[np.ndarray, np.ndarray]:
        """(A_q = ∂²Ψ/∂F²₊ per particle at F(X), Fⁿ). Collective (F(X))."""
        F = self.deform(X)
        if len(self.groups) == 1:  # one material: its blocks as they are, no copy
            return self.energies[self.groups[0][0]].hessian(F), self.p.F
        d2 = self.grid.dim * self.grid.dim
        H = np.empty((F.shape[0], d2, d2))
        for i, sl in self.groups:
            H[sl] = self.energies[i].hessian(F[sl])
        return H, self.p.F

    def destroy(self) -> None:
        for vec in (self._light_global, self._light_local):
            vec.destroy()
