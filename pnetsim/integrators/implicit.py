"""Implicit MPM as optimization: SNES minimizes the incremental potential (docs/method.md §3–4).

One step is a pipeline of named stages:

    momentum P2G → nonlinear solve (F₀ fixed-point loop around SNES) → G2P (F, x)
    → return mapping (F, h) → domain check → migrate

The solve minimizes E(v) over the grid velocities of the nodes with mass
(``potential.IncrementalPotential``; nodes of negligible mass keep their predicted velocity,
``assembly.system.NEGLIGIBLE_MASS``) with PETSc SNES: the objective is E (so the line search
decreases the energy), the function ∇E, the Jacobian the SPD-projected Hessian. Defaults:
``newtonls`` with the ``bt`` line search, CG + GAMG (block size d, rigid-body near-null space)
on the assembled Hessian, or, where the implicit CFL number c Δt / Δx is small, CG + Jacobi on
the Hessian applied matrix-free (``assembly.operator``, ``-pnetsim_matrix_free``).
They are set in code, then ``setFromOptions()``: every ``-snes_*``, ``-ksp_*``, ``-pc_*`` option
works as PETSc users type it (the SNES has no prefix).

Plastic materials use the relaxed energy Ψ(F; F₀, h) (``energy.RelaxedEnergy``); the F₀ loop

    F₀ ← F(v^j),  h ← h(Z(F₀)),  v^{j+1} = argmin E(v; F₀, h)

repeats until max_i φ_i |Δv_i| ≤ ``tolerance · U`` in an iteration (``[integrator]``), with
φ_i = min(1, Σ_q w_iq V⁰_q / Δx^d) the share of node i's cell that material fills and
U = max(max_i |v*_i|, |g| Δt) (``criterion = "velocity"``: φ_i = 1), Δv_i counting the whole
Newton step where the line search shortened it. Newton stops on the same criterion applied to
its undamped step (or PETSc's rtol/atol on ‖∇E‖, or its max_it). Walls: sticky and slip
components are held at zero (identity rows); separating walls are an active set, updated
between solves: a component moving into its wall is held, a held one whose reaction pulls away
from the wall (∂E/∂v_n of the allowed sign) is released. Wall friction is applied to the
solved velocities, as in the explicit step.

Newton starts from v* + Δt ā (``initial_guess = "previous"``): ā is the P2G of the
acceleration each particle took from internal and wall forces in its last step
(``particles.accel``), so a body resting or flowing steadily starts next to its solution.

Faults: a diverged SNES, a NaN, a fixed-point loop at its cap, or solved velocities that would
carry a particle off the grid retry the step from v* (when it started from ā), then as two
steps of Δt/2 from v* (nested up to ``max_cutbacks``); every retry is logged on rank 0; a
step that cannot recover raises ``SimulationError`` naming the step and the cause. A failed
step changes no particle: the particles move only after a converged solve, and a G2P that
would leave the grid is undone.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from pnetsim import log
from pnetsim.assembly.operator import HessianOperator
from pnetsim.assembly.system import ActiveSystem
from pnetsim.boundary import Walls
from pnetsim.config import EnergyConfig, InitialGuess, IntegratorConfig, Scene
from pnetsim.constitutive.model import ConstitutiveModel
from pnetsim.constitutive.plasticity import CONDENSED_TANGENTS
from pnetsim.errors import PnetsimError, SceneError, SimulationError
from pnetsim.grid import Grid
from pnetsim.integrators.anderson import Anderson
from pnetsim.integrators.base import ParticleGridStages, count_outside
from pnetsim.integrators.energy import (
    HESSIAN_KINDS,
    CondensedEnergy,
    ElasticEnergy,
    RelaxedEnergy,
)
from pnetsim.integrators.potential import IncrementalPotential
from pnetsim.particles import ParticleSet
from pnetsim.petsc_options import configure, option_bool, option_choice, petsc_reason

_R = PETSc.SNES.ConvergedReason
REASONS = {v: k for k, v in vars(_R).items() if isinstance(v, int) and not k.startswith("_")}
_KR = PETSc.KSP.ConvergedReason
KSP_REASONS = {v: k for k, v in vars(_KR).items() if isinstance(v, int) and not k.startswith("_")}
#: Which per-particle Hessian the Newton matrix uses for network energies (PETSc option).
HESSIAN_OPTION = "pnetsim_hessian"
#: The Newton matrix of von Mises's condensed energies: ``secant`` or ``consistent`` (PETSc
#: option; ``CondensedEnergy``).
CONDENSED_TANGENT_OPTION = "pnetsim_condensed_tangent"
#: Print each F₀ iteration's largest velocity change on rank 0 (PETSc option, like -snes_monitor).
MONITOR_OPTION = "pnetsim_fixed_point_monitor"
#: Build the Hessian and its preconditioner once per time step, at the first Newton iteration,
#: and reuse them for every F₀ iteration of the step (PETSc option; a lagged SPD matrix keeps
#: Newton a descent method for the energy line search). Default: on when the F₀ loop runs
#: (measured: sand2d K 212 → 142, metal2d with NN = ψ 397 → 305, snow2d unchanged), off
#: otherwise, where it would turn Newton into a chord method.
LAG_OPTION = "pnetsim_jacobian_per_step"
#: Apply the Newton matrix as an operator (``assembly.operator``) with a Jacobi-preconditioned
#: CG instead of assembling it for GAMG (PETSc option, true or false).
MATRIX_FREE_OPTION = "pnetsim_matrix_free"
#: Its default, per dimension: matrix-free where the implicit CFL number c Δt / Δx of the
#: scene's stiffest material is at most this. The mass then dominates the Newton matrix, and
#: Jacobi-CG needs more iterations than GAMG, each the cost of a ∇E evaluation, where
#: assembling costs O(3^{2d}) per particle and GAMG a set-up per step: ×3 more in 3D.
#: Measured (bench/README.md, "Where it stands now"; ``pnetsim bench implicit --repeat 3
#: -pnetsim_matrix_free true|false``): 2D sand2d (3.8), snow2d (5.05), sand2d_fine (7.5),
#: metal2d (30: 184 → 149 ms per step) and metal2d_e3 (51: 197 → 171) faster matrix-free,
#: metal2d_e10 (94: 221 → 332) slower, metal2d_stiff (9.4e3) fails at the F₀ loop's cap, so
#: the crossover is near 60 and 50 leaves a margin; 3D sand3d (0.94), snow3d (2.5), metal3d
#: (9.3: 1612 → 538 ms), metal3d_e10 (29: 2652 → 1266) and metal3d_e100 (93: 5105 → 2131)
#: faster, nothing measured above, so 100. (snow2d was slower matrix-free until the F₀ loop's
#: Anderson mixing weighed nodes by mass: it hit the loop's cap.)
MATRIX_FREE_CFL = {2: 50.0, 3: 100.0}
#: Preconditioners that need no assembled matrix (the matrix-free operator has a diagonal).
MATRIX_FREE_PCS = ("jacobi", "none")
#: The norm Jacobi-CG on the operator stops on (``-ksp_norm_type`` wins; another
#: ``-ksp_type`` keeps its own default): CG's natural norm
#: sqrt(rᵀ D⁻¹ r) reaches ``KSP_RTOL`` in fewer iterations than the preconditioned one with the
#: same F₀ and Newton counts (measured, bench/README.md: CG iterations per Newton step sand2d
#: 10.1 → 7.4, sand3d 2.6 → 2.3, metal3d 58.9 → 19.1). Assembled systems keep GAMG's
#: preconditioned norm: metal2d_stiff's F₀ loop took 12.0 iterations per step on the natural
#: one against 7.2.
MATRIX_FREE_NORM = PETSc.KSP.NormType.NATURAL
#: A trust region truncates the step: the velocity criterion (the Newton step's size) would
#: take a step cut short by the radius for a converged one. Measured: the stiff metal's
#: condensed energy under ``-snes_type newtontr`` "converged" in one iteration per step while
#: the ball fell through the bar (runs/experiments/README.md, "metal2d_stiff").
_TRUST_REGION = (
    "truncates Newton steps to its trust region, and pnetsim's convergence test measures the "
    "step (a step cut short would pass for a converged one)"
)
#: SNES types refused before any output, with what each does that the implicit step cannot
#: take, or needs that pnetsim's SNES has not (each of the latter stopped at the first step
#: with PETSc's own message, on snow2d).
UNSUPPORTED_SNES_TYPES = {
    "newtontr": _TRUST_REGION,
    "newtontrdc": _TRUST_REGION,
    "fas": "builds a hierarchy of SNESes with matrices of its own, which pnetsim cannot fill",
    "nasm": "solves on subdomains of the SNES's DM, and pnetsim's SNES has no DM to split",
    "aspin": "solves on subdomains of the SNES's DM, and pnetsim's SNES has no DM to split",
    "patch": "solves on patches of a DMPlex mesh, and pnetsim's grid is a DMDA",
    "shell": "runs a solve routine set in code (SNESShellSetSolve), which pnetsim does not set",
    "newtonal": "continues a load parameter along an arc length, and pnetsim's energy has none",
    "vinewtonssls": (
        "is a semismooth method for bound constraints, which pnetsim does not set: its line "
        "search reduces ‖∇E‖, not the energy, and failed on an elastic drop"
    ),
}
#: SNES types that need the assembled Newton matrix: refused matrix-free (``ngs`` colours it;
#: it ran on snow2d and an elastic drop with ``-pnetsim_matrix_free false``).
ASSEMBLED_SNES_TYPES = ("ngs",)
#: PETSc's initial-guess option of a KSP (``-ksp_guess_type fischer|pod``): its saved vectors
#: keep the size of the first system, and the active DOFs change in number as bodies move
#: (PETSc 3.26 stops with "Incompatible vector local lengths" at the next solve; measured
#: before the size changed, sand2d: CG iterations 7.23 → 6.58–6.73 per Newton step). Refused.
GUESS_OPTION = "ksp_guess_type"
#: PETSc's finite-difference Jacobians (``-snes_fd``, ``-snes_fd_color``): pnetsim hands SNES
#: its own Newton matrix callback after ``setFromOptions``, which would replace theirs unseen,
#: and a finite-difference Jacobian of ∇E costs a gradient evaluation per unknown (or colour).
#: Refused; ``-snes_test_jacobian`` checks pnetsim's Hessian against differences instead.
FD_JACOBIAN_OPTIONS = ("snes_fd", "snes_fd_color")
#: ``-snes_lag_jacobian -2``: PETSc builds the Newton matrix once, at the run's first Newton
#: iteration, and never again; pnetsim's belongs to one step's particles and active nodes, and
#: the first renumbering of the active nodes leaves it unassembled (assembled: PETSc stops) or
#: of the old size (matrix-free: the product fails). Refused; ``-pnetsim_jacobian_per_step``
#: and ``-snes_lag_jacobian N -snes_lag_jacobian_persists`` lag it safely.
LAG_ONCE = -2
#: Preconditioners that need no matrix at all: under ``-snes_mf`` PETSc's finite-difference
#: operator replaces both of pnetsim's matrices, and it has neither entries nor a diagonal.
MATRIX_LESS_PCS = ("none", "shell")
#: Options prefix of the linear solver a failed linear solve is retried with.
ROBUST_PREFIX = "robust_"
#: GAMG smoother of both solvers: one SOR sweep as Richardson smoother needs no eigenvalue
#: estimate (Chebyshev's can fail on a freshly contacting stiff system).
GAMG_SMOOTHER = {"mg_levels_ksp_type": "richardson", "mg_levels_pc_type": "sor"}
#: The main solver's GAMG aggregates are unsmoothed (``-pc_gamg_agg_nsmooths 0``) up to this
#: implicit CFL number c Δt / Δx, smoothed once above it. Unsmoothed aggregation has the
#: cheaper set-up, which every Newton step pays: with the SOR smoother it took K from
#: 458/309/52 (Chebyshev/Jacobi, smoothed aggregation, rtol 1e-4) to 165/224/28 on
#: metal2d/sand2d/snow2d with KSP_RTOL (``bench/implicit_designs.sh``, bench/README.md "Linear
#: solver settings"). Where stiffness dominates the mass, the smoothed prolongator's better
#: coarse spaces for elasticity outweigh its set-up. Measured (bench/README.md, "Smoothed
#: aggregation for the stiff systems"; ``pnetsim bench implicit --cases C --set dt=DT
#: [-pc_gamg_agg_nsmooths 1]``, side by side): unsmoothed faster at 51 (metal2d_e3, 11 %) and
#: 94 (metal2d_e10, 4–7 %), smoothed faster at 188 (metal2d_e10 at Δt = 2e-3, 11 %), 282
#: (25 %), 939 (2.6×, and no cutback) and 9.4e3 (metal2d_stiff, 9–18 %).
SMOOTHED_AGGREGATION_CFL = 150.0
#: In 2D, above this implicit CFL number c Δt / Δx (and on grids of at most
#: ``DIRECT_SOLVER_MAX_DOFS``), the main solver's preconditioner is a sparse Cholesky
#: factorization instead of GAMG: PETSc's own, in quotient minimum degree order (on more than
#: one rank ``redundant``: every rank factors the whole system, which PETSc's sequential
#: factorization needs), refactored every ``DIRECT_SOLVER_LAG``-th Newton iteration
#: (``-snes_lag_preconditioner``), CG running on the current matrix. There, stiffness
#: dominates the mass by up to 10⁸ and the secant tangent's soft plastic zone sits between
#: stiff bodies: CG + GAMG took 40–60 iterations per Newton step. Measured (bench/README.md,
#: "A lagged Cholesky factorization for the stiff 2D systems"; bench workers ``--set dt=DT
#: [-- -pc_type cholesky ...]``, side by side): GAMG faster at 51 (metal2d_e3, 1.9×), 94
#: (1.9×) and 188 (1.2×), the factorization at 282 (1.16×), 939 (2.2×) and 9.4e3
#: (metal2d_stiff, 2.9×: 9.6 Newton iterations per step against 12.2, 5 CG iterations each
#: against 41). 3D keeps GAMG: a 3D factorization's fill grows as n^(4/3).
DIRECT_SOLVER_CFL = 250.0
#: Refactor every third Newton iteration: metal2d_stiff's step took 1.58, 1.41, 1.45, 1.58 s at
#: a lag of 2, 3, 4, 6 (nested dissection order; 2.8, 4.8, 8.7, 14.7 CG iterations per Newton
#: step), and 3.70 s with one factorization per solve (69 CG iterations per Newton step),
#: against 3.53 s with GAMG.
DIRECT_SOLVER_LAG = 3
#: The direct solver's size limit, in grid DOFs (nodes × 2; the active ones are fewer): 2D fill
#: grows as n log n and the factorization as n^1.5, GAMG's work as n. At 263 k (the bench's
#: metal2d_stiff_fine, Δx halved: 58 k unknowns) the factorization was still 2.8× faster (86
#: against 239 s per step, both with cutbacks); the limit itself is not measured.
DIRECT_SOLVER_MAX_DOFS = 300_000
#: CG's relative tolerance: inexact Newton steps (the velocity criterion, not the linear solve,
#: decides when a step is done). 1e-1 since Newton starts from the previous acceleration:
#: Newton and F₀ iterations per step did not grow, CG iterations per Newton step halved
#: (bench/README.md, "Where it stands now").
KSP_RTOL = 1e-1
#: Newton's cap per solve (``-snes_max_it`` wins). The stiff metal's impact step converges at
#: Δt = 1e-2 in 44 iterations; at a cap of 30 it failed there, and the two half steps of
#: its cutback took 23 more: 60 took metal2d_stiff from 19.7 to 23.8 times explicit's speed,
#: its ball 0.4 Δx from the explicit one's instead of 0.9 (bench/README.md, "Newton's cap").
SNES_MAX_IT = 60


def _default_options(prefix: str, values: dict[str, str]) -> None:
    """Put ``values`` under ``prefix`` into PETSc's options database where the user set none.

    They stay there: GAMG reads its level smoothers' options at PCSetUp, not at
    setFromOptions. Only pushed when the solver is GAMG, so ``-pc_type lu`` leaves no unused
    option behind; and marked as read (a query does that), so that a hierarchy of one level,
    which has no smoothers to read them, does not make PETSc list pnetsim's own defaults as
    unused options at exit."""
    if PETSc.Options().getString(prefix + "pc_type", "gamg") != "gamg":
        return
    _put_unset(prefix, values)


def _put_unset(prefix: str, values: dict[str, str]) -> list[str]:
    """Put ``values`` under ``prefix`` into PETSc's options database where the user set none,
    each marked as read; returns the keys it put there."""
    opts, put = PETSc.Options(), []
    for key, value in values.items():
        if not opts.hasName(prefix + key):
            opts.setValue(prefix + key, value)
            opts.getString(prefix + key)
            put.append(prefix + key)
    return put


def _global_max_abs(a: np.ndarray, comm: MPI.Comm) -> float:
    """max |a| over every rank's entries (0 where a rank has none). Collective."""
    return comm.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)


class StepFailure(PnetsimError):
    """A step that did not converge (retried with a smaller Δt)."""


def wall_constraints(walls: Walls, owned_shape: tuple[int, ...], dim: int):
    """Per owned node and component: held at zero (sticky, slip), and the separating-wall sign
    s (−1 on min faces, +1 on max faces, 0 elsewhere): v is admissible when s·v ≤ 0."""
    fixed = np.zeros((*owned_shape, dim), bool)
    sign = np.zeros((*owned_shape, dim), np.int8)
    for rule in walls.rules:
        if rule.kind == "sticky":
            fixed[rule.index] = True
        elif rule.kind == "slip":
            fixed[rule.index][..., rule.axis] = True
        else:
            sign[rule.index][..., rule.axis] = rule.side
    sign[fixed] = 0
    return fixed.reshape(-1, dim), sign.reshape(-1, dim)


class ImplicitIntegrator(ParticleGridStages):
    """Advances ``self.particles`` by implicit steps. Collective: ``step``."""

    #: The robust retry solver's multigrid reads its options only when a linear solve fails.
    late_option_prefixes = (ROBUST_PREFIX,)

    @classmethod
    def time_stepping(cls, scene: Scene) -> tuple[float, int]:
        """Any Δt: stability comes from the method; accuracy is the scene's choice."""
        return scene.integrator.dt, 1

    @classmethod
    def from_scene(cls, scene: Scene, grid: Grid, particles: ParticleSet, walls: Walls):
        models = [scene.materials[name] for name in scene.material_names]
        energies = [
            _energy_for(
                name,
                scene.materials[name],
                scene.energies.get(name, EnergyConfig()),
                scene.integrator.regularize,
            )
            for name in scene.material_names
        ]
        return cls(
            grid, particles, models, walls, scene.integrator.gravity, energies, scene.integrator
        )

    def __init__(
        self,
        grid: Grid,
        particles: ParticleSet,
        models: Sequence[ConstitutiveModel],
        walls: Walls,
        gravity: Sequence[float],
        energies: Sequence | None = None,
        settings: IntegratorConfig | None = None,
    ) -> None:
        super().__init__(grid, particles, models, walls, gravity)
        self.settings = settings or IntegratorConfig(type="implicit")
        self.energies = (
            list(energies)
            if energies is not None
            else [_energy_for(m.name, m, EnergyConfig()) for m in self.models]
        )
        self.relaxed = any(e.relaxed for e in self.energies)
        self._anderson = Anderson(self.settings.anderson_depth, grid.comm)
        # the P2G's nodal volume and previous-acceleration momentum (``_momentum_p2g``), and
        # the solved acceleration on the grid (``_record_acceleration``)
        self._vol, self._vol_local = grid.create_global(scalar=True), grid.create_local(scalar=True)
        self._acc_mom, self._acc_mom_local = grid.create_global(), grid.create_local()
        self._acc, self._acc_local = grid.create_global(), grid.create_local()
        self._one_newton = False
        self.matrix_free = option_bool(
            MATRIX_FREE_OPTION, self.implicit_cfl() <= MATRIX_FREE_CFL[grid.dim]
        )
        self.system = ActiveSystem(grid, assembled=not self.matrix_free)
        self.potential = IncrementalPotential(grid, self.system, self.energies)
        self._operator = HessianOperator(grid, self.system) if self.matrix_free else None
        self.potential.operator = self._operator
        owned_shape = grid.owned.shape_czyx
        self._wall_fixed, self._wall_sign = wall_constraints(walls, owned_shape, grid.dim)
        self._X: PETSc.Vec | None = None
        self._G: PETSc.Vec | None = None
        self.snes = self._create_snes()
        self._robust_ksp = self._create_robust_ksp()
        self.stats = {
            "steps": 0,
            "fixed_point": 0,
            "newton": 0,
            "ksp": 0,
            "cutbacks": 0,
            "inertial_retries": 0,
            "robust_solves": 0,
        }
        self._reported = dict(self.stats)
        #: One warning per material whose yield strain the F₀ tolerance exceeded
        #: (``_check_tolerance``), without its "pnetsim: WARNING: " prefix.
        self.tolerance_warnings: list[str] = []
        #: The warning ``_check_linear_tolerance`` gave (once a run), or None.
        self.solver_warning: str | None = None
        self._solver_checked = False
        self.contraction: list[float] = []
        #: F₀ iterations of each step solved since the last ``progress_info`` (a mean hides the
        #: impacts: snow2d's flight takes one per step, its impact 9–39).
        self.fixed_point_counts: list[int] = []

    @property
    def options_read(self) -> bool:
        """True after the first Newton step: SNES and KSP read their options when created, the
        preconditioner (GAMG's levels) at its first set-up."""
        return self.stats["newton"] > 0

    def implicit_cfl(self) -> float:
        """c Δt / Δx at the scene's Δt for the stiffest material (c: its P-wave speed)."""
        c = max(m.wave_speed() for m in self.models)
        return c * self.settings.dt / self.grid.dx

    def gamg_smooths(self) -> int:
        """Smoothing steps of the main solver's GAMG aggregates: 1 above
        ``SMOOTHED_AGGREGATION_CFL``, else 0 (``-pc_gamg_agg_nsmooths`` wins)."""
        return int(self.implicit_cfl() > SMOOTHED_AGGREGATION_CFL)

    def direct_solver(self) -> bool:
        """Whether the main solver's default preconditioner is the lagged Cholesky
        factorization (``DIRECT_SOLVER_CFL``): an assembled 2D system above that CFL number on
        a grid of at most ``DIRECT_SOLVER_MAX_DOFS``."""
        grid = self.grid
        return (
            not self.matrix_free
            and grid.dim == 2
            and self.implicit_cfl() > DIRECT_SOLVER_CFL
            and grid.dim * int(np.prod(grid.da.getSizes())) <= DIRECT_SOLVER_MAX_DOFS
        )

    # ------------------------------------------------------------------------------ solver
    def _create_snes(self) -> PETSc.SNES:
        snes = PETSc.SNES().create(comm=self.grid.comm)
        snes.setType(PETSc.SNES.Type.NEWTONLS)
        snes.getLineSearch().setType(PETSc.SNESLineSearch.Type.BT)
        snes.setTolerances(rtol=1e-10, atol=1e-50, stol=0.0, max_it=SNES_MAX_IT)
        snes.setObjective(self.potential.objective)
        ksp = snes.getKSP()
        ksp.setType(PETSc.KSP.Type.CG)
        ksp.setTolerances(rtol=KSP_RTOL, max_it=500)
        opts = PETSc.Options()
        scoped: list[str] = []  # defaults only this SNES's setFromOptions reads
        if self.matrix_free:
            ksp.getPC().setType(PETSc.PC.Type.JACOBI)
        elif self.direct_solver() and not opts.hasName("pc_type") and not opts.hasName("snes_mf"):
            scoped = self._set_direct_solver(ksp.getPC())
        else:
            ksp.getPC().setType(PETSc.PC.Type.GAMG)
            ksp.getPC().setGAMGSmooths(self.gamg_smooths())
            _default_options("", GAMG_SMOOTHER)
        self.potential.lag_per_step = option_bool(LAG_OPTION, self.relaxed)
        # before setFromOptions: some types (aspin) fail there with PETSc's own message
        self._check_snes_type(opts.getString("snes_type", PETSc.SNES.Type.NEWTONLS), opts)
        try:
            configure(
                snes.setFromOptions, "implicit solver", "check its -snes_*, -ksp_*, -pc_* options"
            )
        finally:
            for key in scoped:
                opts.delValue(key)
        self._check_solver_options(snes, opts)
        #: ``-snes_mf``: PETSc's finite-difference operator is the only matrix (no robust retry)
        self._fd_operator_only = opts.getBool("snes_mf", False)
        if self.matrix_free and ksp.getType() == PETSc.KSP.Type.CG:
            # after setFromOptions: only CG has this norm, and -ksp_type may have changed it
            if not opts.hasName(f"{ksp.getOptionsPrefix() or ''}ksp_norm_type"):
                ksp.setNormType(MATRIX_FREE_NORM)
        snes.setConvergenceTest(self._converged)
        hessian = option_choice(HESSIAN_OPTION, HESSIAN_KINDS)
        tangent = option_choice(
            CONDENSED_TANGENT_OPTION, CONDENSED_TANGENTS, CondensedEnergy.DEFAULT_TANGENT
        )
        for e in self.energies:
            if e.relaxed:
                e.hessian_kind = hessian
            elif isinstance(e, CondensedEnergy):
                e.tangent = tangent
        self._monitor = option_bool(MONITOR_OPTION, False)
        return snes

    def _set_direct_solver(self, pc: PETSc.PC) -> list[str]:
        """Make ``pc`` the lagged Cholesky preconditioner (``DIRECT_SOLVER_CFL``); called only
        where the user set no ``-pc_type`` (nor ``-snes_mf``, which has no matrix). The lag
        and, on more than one rank, the redundant solver's inner preconditioner are PETSc
        options (petsc4py sets neither), put into the database where the user set none:
        returns those this SNES's ``setFromOptions`` alone should read (the lag), to take out
        again after it."""
        ordering = PETSc.Mat.OrderingType.QMD
        if self.grid.comm.size == 1:
            pc.setType(PETSc.PC.Type.CHOLESKY)
            pc.setFactorOrdering(ordering)
        else:  # read at the redundant solver's set-up: they stay, like GAMG's smoother
            pc.setType(PETSc.PC.Type.REDUNDANT)
            _put_unset(
                "redundant_", {"pc_type": "cholesky", "pc_factor_mat_ordering_type": ordering}
            )
        return _put_unset("", {"snes_lag_preconditioner": str(DIRECT_SOLVER_LAG)})

    def _check_solver_options(self, snes: PETSc.SNES, opts: PETSc.Options) -> None:
        """Refuse, before any output, the solver options the implicit step cannot honour: a
        preconditioner that needs the matrix a matrix-free solve leaves out, a KSP initial
        guess (its vectors keep the system's first size), and the Newton-matrix options
        (``_check_newton_matrix_options``). The SNES type was checked before PETSc read the
        options (``_check_snes_type``)."""
        ksp = snes.getKSP()
        self._check_newton_matrix_options(snes, opts)
        if self.matrix_free and ksp.getPC().getType() not in MATRIX_FREE_PCS:
            raise SceneError(
                "-pc_type",
                f"{ksp.getPC().getType()} needs the assembled matrix, which "
                f"{self._matrix_free_leaves_out()}: use -pc_type {' or '.join(MATRIX_FREE_PCS)}, "
                f"or add -{MATRIX_FREE_OPTION} false",
            )
        for prefix in (ksp.getOptionsPrefix() or "", ROBUST_PREFIX):
            if opts.hasName(prefix + GUESS_OPTION):
                raise SceneError(
                    f"-{prefix}{GUESS_OPTION}",
                    "a KSP initial guess keeps vectors of the system's first size, and the "
                    "implicit system's size changes whenever nodes gain or lose mass: PETSc "
                    "would stop at the next solve. Leave it out (Newton already starts from "
                    "the previous acceleration)",
                )

    def _check_snes_type(self, snes_type: str, opts: PETSc.Options) -> None:
        """Refuse, before any output, a SNES type the implicit step cannot run: those of
        ``UNSUPPORTED_SNES_TYPES`` (a trust region among them: its truncated steps would pass
        pnetsim's step test), ``composite`` and ``python`` without the sub-solvers or class
        they run, and ``ASSEMBLED_SNES_TYPES`` on a matrix-free Newton matrix."""
        use = "use newtonls (the default, with the energy line search) or qn"
        if snes_type in UNSUPPORTED_SNES_TYPES:
            raise SceneError(
                "-snes_type", f"{snes_type} {UNSUPPORTED_SNES_TYPES[snes_type]}; {use}"
            )
        for kind, what, option in (
            ("composite", "solvers", "snes_composite_sneses"),
            ("python", "class", "snes_python_type"),
        ):
            if snes_type == kind and not opts.hasName(option):
                raise SceneError(
                    "-snes_type",
                    f"{kind} runs the {what} that -{option} names, and none is named; {use}",
                )
        if self.matrix_free and snes_type in ASSEMBLED_SNES_TYPES:
            raise SceneError(
                "-snes_type",
                f"{snes_type} needs the assembled Newton matrix, which "
                f"{self._matrix_free_leaves_out()}: add -{MATRIX_FREE_OPTION} false, or {use}",
            )

    def _matrix_free_leaves_out(self) -> str:
        """How a refusal says that this run's Newton matrix is matrix-free, and why."""
        return (
            f"-{MATRIX_FREE_OPTION} (default where the implicit CFL number is at most "
            f"{MATRIX_FREE_CFL[self.grid.dim]:g}; here {self.implicit_cfl():.3g}) leaves out"
        )

    @staticmethod
    def _check_newton_matrix_options(snes: PETSc.SNES, opts: PETSc.Options) -> None:
        """PETSc's options that copy, freeze or replace the Newton matrix, before any output.
        Refused: a nonlinear preconditioner (``-npc_snes_type``), ``-snes_lag_jacobian -2``
        (``LAG_ONCE``), ``-snes_fd`` and ``-snes_fd_color`` (``FD_JACOBIAN_OPTIONS``).
        ``-snes_mf`` (finite-difference products of ∇E, no matrix: PETSc's "no
        preconditioning") gets ``-pc_type none`` unless the command line names a
        preconditioner, and one that needs a matrix is refused (PETSc fails at the first
        solve, and PCJacobi again when it is destroyed)."""
        if snes.hasNPC():
            raise SceneError(
                "-npc_snes_type",
                "a nonlinear preconditioner is a SNES of its own, made by PETSc around copies "
                "of pnetsim's matrices, which go stale when the active nodes change (PETSc "
                "then hands pnetsim a matrix it did not make): solve with newtonls or qn",
            )
        if opts.hasName("snes_lag_jacobian") and opts.getInt("snes_lag_jacobian") == LAG_ONCE:
            raise SceneError(
                "-snes_lag_jacobian",
                f"{LAG_ONCE} keeps the run's first Newton matrix for every later step, and "
                f"pnetsim's belongs to one step's particles and active nodes (it no longer "
                f"fits once they change): use -{LAG_OPTION} (one matrix per time step) or "
                f"-snes_lag_jacobian N -snes_lag_jacobian_persists",
            )
        for name in FD_JACOBIAN_OPTIONS:
            if opts.getBool(name, False):
                raise SceneError(
                    f"-{name}",
                    "pnetsim sets its own Newton matrix (the exact Hessian, SPD-projected), "
                    "which would replace PETSc's finite-difference one without a word, and a "
                    "finite-difference Jacobian of the energy's gradient costs one gradient "
                    "evaluation per unknown: check pnetsim's matrix with -snes_test_jacobian, "
                    "or take finite-difference products with -snes_mf_operator",
                )
        if not opts.getBool("snes_mf", False):
            return
        ksp = snes.getKSP()
        pc = ksp.getPC()
        if not opts.hasName(f"{ksp.getOptionsPrefix() or ''}pc_type"):
            pc.setType(PETSc.PC.Type.NONE)
        elif pc.getType() not in MATRIX_LESS_PCS:
            raise SceneError(
                "-snes_mf",
                f"PETSc's finite-difference operator is then the only matrix, and -pc_type "
                f"{pc.getType()} needs the entries or the diagonal of one: leave -pc_type out "
                f"(none), or use -snes_mf_operator (finite-difference products, preconditioned "
                f"from pnetsim's Newton matrix)",
            )

    def _attach_system(self) -> None:
        """Hand the (re)built active system's matrix and vectors to SNES."""
        for vec in (self._X, self._G):
            if vec is not None:
                vec.destroy()
        self.snes.reset()
        self._robust_ksp.reset()  # it keeps the old-size operators from its last retry
        self._X = self.system.create_vec()
        self._G = self.system.create_vec()
        self.snes.setFunction(self.potential.gradient, self._G)
        mat = self._operator.resize() if self.matrix_free else self.system.matrix()
        self.snes.setJacobian(self.potential.hessian, mat, mat)

    def _converged(self, snes: PETSc.SNES, its: int, norms: tuple[float, float, float]) -> int:
        """Velocity criterion: the last Newton step, undamped, changes no nodal velocity by
        more than vtol (a step the line search shortened says nothing about the distance to
        the minimizer); or PETSc's ‖∇E‖ tests (``-snes_rtol``, ``-snes_atol``), capped by
        ``-snes_max_it``."""
        _, _, fnorm = norms
        rtol, atol, _, max_it = snes.getTolerances()
        if not np.isfinite(fnorm):
            return _R.DIVERGED_FNORM_NAN
        if its == 0:
            self._fnorm0 = fnorm
            return _R.CONVERGED_FNORM_ABS if fnorm <= atol else _R.ITERATING
        if self._one_newton:  # nesting = "newton": F₀ moves after every Newton step
            return _R.CONVERGED_ITS
        if self._newton_step() <= self._vtol:
            return _R.CONVERGED_SNORM_RELATIVE
        if fnorm <= atol:
            return _R.CONVERGED_FNORM_ABS
        if fnorm <= rtol * self._fnorm0:
            return _R.CONVERGED_FNORM_RELATIVE
        if its >= max_it:
            return _R.DIVERGED_MAX_IT
        return _R.ITERATING

    def _minimize(self) -> None:
        """One SNES solve from the current ``self._X``; a failure raises ``StepFailure``.

        A failed linear solve (e.g. GAMG's Chebyshev smoother found indefinite on a stiff,
        freshly contacting system) is retried once with the robust linear solver; a
        matrix-free solve assembles the matrix for it (CG keeps the operator). Under
        ``-snes_mf`` there is no matrix for its GAMG (PETSc would fail on the
        finite-difference operator), so the step fails to the Δt cutback at once."""
        reason = self._snes_solve()
        if reason == _R.DIVERGED_LINEAR_SOLVE and not self._fd_operator_only:
            # Its smoother defaults enter the database only now: GAMG reads them at PCSetUp,
            # and defaults nobody reads would be reported as unused options at exit.
            _default_options(ROBUST_PREFIX, GAMG_SMOOTHER)
            main = self.snes.getKSP()
            self.snes.setKSP(self._robust_ksp)
            if self.matrix_free:
                op = self._operator.mat
                self.snes.setJacobian(self.potential.hessian, op, self.system.matrix())
            try:
                reason = self._snes_solve()
            finally:
                self.snes.setKSP(main)
                if self.matrix_free:
                    self.snes.setJacobian(self.potential.hessian, op, op)
            self.stats["robust_solves"] += 1
        if reason < 0:
            why = f"SNES {REASONS.get(reason, reason)}"
            if reason == _R.DIVERGED_LINEAR_SOLVE and self._fd_operator_only:
                why += " (no robust retry under -snes_mf: it leaves no matrix to precondition)"
            elif reason == _R.DIVERGED_LINEAR_SOLVE:  # say how the robust linear solve failed
                ksp = self._robust_ksp
                kr = ksp.getConvergedReason()
                why += f" (robust CG + GAMG: KSP {KSP_REASONS.get(kr, kr)}"
                why += f" after {ksp.getIterationNumber()} iterations)"
            raise StepFailure(why)

    def _snes_solve(self) -> int:
        self.snes.solve(None, self._X)
        self.stats["newton"] += self.snes.getIterationNumber()
        self.stats["ksp"] += self.snes.getLinearSolveIterations()
        return self.snes.getConvergedReason()

    def _create_robust_ksp(self) -> PETSc.KSP:
        """CG + GAMG with SOR-Richardson smoothing (no eigenvalue estimates, whatever the main
        solver's options say) and up to 2000 iterations. Options prefix ``robust_``."""
        ksp = PETSc.KSP().create(comm=self.grid.comm)
        ksp.setOptionsPrefix(ROBUST_PREFIX)
        ksp.setType(PETSc.KSP.Type.CG)
        ksp.setTolerances(rtol=KSP_RTOL, max_it=2000)
        ksp.getPC().setType(PETSc.PC.Type.GAMG)
        configure(
            ksp.setFromOptions, "robust linear solver", f"check its -{ROBUST_PREFIX}* options"
        )
        return ksp

    # ------------------------------------------------------------------------------ stages
    def _predict(self, dt: float, guess: InitialGuess) -> np.ndarray:
        """Number the active DOFs; v* = v^n + Δt g there; the initial guess (v*, or v* + Δt ā
        for ``guess = "previous"``) and constraints; the light nodes' velocity, which the solve
        keeps at their v*."""
        sys, d = self.system, self.grid.dim
        if sys.update(self._mass) or self._X is None:
            self._attach_system()
        light = sys.light_nodes
        m_light = self._mass.getArray(readonly=True)[light]
        p_light = self._mom.getArray(readonly=True).reshape(-1, d)[light]
        self._v_light = p_light / m_light[:, None] + dt * self.gravity
        n = sys.n_local * d
        mom = np.empty(n)
        sys.from_grid(self._mom, mom)
        v_star = mom / sys.dof_mass + np.tile(dt * self.gravity, sys.n_local)
        scale = max(_global_max_abs(v_star, self.grid.comm), np.linalg.norm(self.gravity) * dt)
        self._vtol = self.settings.tolerance * max(scale, 1e-12)
        if not self.tolerance_warnings:  # until it has warned: U grows as bodies speed up
            self._check_tolerance(dt)
        if not self._solver_checked:
            self._check_linear_tolerance()
        self._weight = self._fill_fractions() if self.settings.criterion == "volume" else None
        self._sign = self._wall_sign[sys.owned_nodes].ravel()
        self._wall_held = self._wall_fixed[sys.owned_nodes].ravel()
        self._held = self._wall_held | (self._sign * v_star > 0)
        x = self._X.getArray()
        x[:] = v_star
        if guess == "previous":
            x += dt * self._previous_acceleration()
        x[self._held] = 0.0
        return v_star

    def _check_tolerance(self, dt: float) -> None:
        """Warn on rank 0 (once a run) where the velocity tolerance lets a step's strain err by
        more than a material's yield strain ε_y = σ_Y/E: a nodal velocity error of vtol across
        one cell is a strain error of vtol Δt / Δx per step, which the return mapping turns
        into plastic flow (or, volumetric, stored energy) that is the solver's, not the
        material's. A bound, not a measurement: runs/experiments/README.md (metal2d_stiff): at
        E = 1e10 the F₀ loop's runs sank or bounced where the explicit one stopped, and the
        condensed energy's run at tolerance 1e-3 warns and matches it within 1 Δx. vtol is
        global: no communication."""
        strain = self._vtol * dt / self.grid.dx
        for model in self.models:
            yield_strain = model.yield_strain()
            if yield_strain is None or strain <= yield_strain:
                continue
            warning = (
                f"step {self.step_index + 1}: the implicit tolerance "
                f"({self.settings.tolerance:g} x {self._vtol / self.settings.tolerance:.3g}"
                f" m/s) allows a strain error of up to {strain:.2g} per step, "
                f"{strain / yield_strain:.3g} times the yield strain sigma_Y/E = "
                f"{yield_strain:.2g} of material {model.name!r}: where a step errs that much, "
                f"its plastic flow is the solver's error; check the run against one at a "
                f"tighter [integrator] tolerance or dt"
            )
            self.tolerance_warnings.append(warning)
            self._say(f"WARNING: {warning}")

    def _check_linear_tolerance(self) -> None:
        """Warn on rank 0 (once a run) where CG may stop above ``KSP_RTOL``: ``-ksp_rtol``
        above it, or ``-snes_ksp_ew`` with an Eisenstat-Walker tolerance that can exceed it
        (PETSc's default ``-snes_ksp_ew_rtolmax`` is 0.9). The velocity criterion measures the
        Newton step, which a solve stopped early shortens: a step cut short by CG passes for a
        converged one. Measured on metal2d_stiff (bench/README.md, "Looser linear solves"):
        at ``-ksp_rtol 0.3`` the ball sank 4.4 cm deeper, under ``-snes_ksp_ew`` through the
        bar at 1.2 m/s, both faster. No communication: options are the same on every rank."""
        self._solver_checked = True
        ksp = self.snes.getKSP()
        if self.snes.getUseEW():
            ew = self.snes.getParamsEW()
            loosest, option = max(ew["rtol_0"], ew["rtol_max"]), "-snes_ksp_ew"
        else:
            loosest, option = ksp.getTolerances()[0], "-ksp_rtol"
        if loosest <= KSP_RTOL:
            return
        self.solver_warning = (
            f"{option} lets CG stop at a relative residual of up to {loosest:g} (pnetsim's "
            f"default {KSP_RTOL:g}), and the implicit step's convergence test measures the "
            f"Newton step, which a solve stopped early shortens: a step cut short can pass for "
            f"a converged one (on metal2d_stiff the ball sank deeper, and through the bar "
            f"under -snes_ksp_ew); check the run against one at the default"
        )
        self._say(f"WARNING: {self.solver_warning}")

    def _momentum_p2g(self) -> None:
        """P2G of mass and momentum (no stress) and, in the same pass, what ``_predict`` reads:
        the nodal volume Σ_q w_iq V⁰_q (``criterion = "volume"``) and the momentum
        Σ_q w_iq m_q a_q of the particles' previous accelerations (``initial_guess =
        "previous"``). Collective."""
        volume = (self._vol_local, self._vol) if self.settings.criterion == "volume" else None
        accel = None
        if self.settings.initial_guess == "previous":
            accel = (self.particles.accel, self._acc_mom_local, self._acc_mom)
        self._transfer(stress_scale=0.0, volume=volume, accel=accel)

    def _previous_acceleration(self) -> np.ndarray:
        """ā_i = Σ_q w_iq m_q a_q / m_i per active DOF, a_q = ``particles.accel`` (the
        acceleration each particle took from internal and wall forces in its last implicit
        step), from the last ``_momentum_p2g``."""
        sys = self.system
        momentum = np.empty(sys.n_local * self.grid.dim)
        sys.from_grid(self._acc_mom, momentum)
        return momentum / sys.dof_mass

    def _record_acceleration(self, v: np.ndarray, v_star: np.ndarray, dt: float) -> None:
        """Put (v_i − v*_i) / Δt on the grid's active DOFs (zero on light and empty nodes, which
        keep v*), for G2P to leave Σ_i w_iq (v_i − v*_i) / Δt in ``particles.accel``: the
        next step's ā. Collective."""
        self.system.to_grid((v - v_star) / dt, self._acc)
        self.grid.da.globalToLocal(self._acc, self._acc_local)

    def _fill_fractions(self) -> np.ndarray:
        """φ_i = min(1, Σ_q w_iq V⁰_q / Δx^d) per active DOF: the share of node i's cell that
        material fills (partition of unity: 1 inside a body at its reference volume), from the
        nodal volume of the last ``_momentum_p2g``."""
        grid = self.grid
        volume = self._vol.getArray(readonly=True)[self.system.owned_nodes]
        return np.repeat(np.minimum(volume / grid.dx**grid.dim, 1.0), grid.dim)

    def _weighted(self, x: np.ndarray, previous: np.ndarray | float) -> np.ndarray:
        """Per DOF, the change that ``tolerance`` bounds: |Δv_i| (``criterion = "velocity"``)
        or φ_i |Δv_i| (``"volume"``)."""
        dx = np.abs(x - previous)
        return dx if self._weight is None else self._weight * dx

    def _change(self, x: np.ndarray, previous: np.ndarray | float) -> float:
        """The largest weighted nodal change between two velocity iterates. Collective."""
        return _global_max_abs(self._weighted(x, previous), self.grid.comm)

    def _newton_step(self) -> float:
        """The largest weighted nodal change of the last Newton step, undamped: the search
        direction Y (x_new = x_old − λ Y), which SNES keeps unscaled. Collective."""
        return self._change(self.snes.getSolutionUpdate().getArray(readonly=True), 0.0)

    def _print_iteration(self, iteration: int, x, start, change: float, moved_walls: bool) -> None:
        """``-pnetsim_fixed_point_monitor``: the iteration's change and how many DOFs exceed
        the tolerance. Collective."""
        above = self.grid.comm.allreduce(
            int(np.count_nonzero(self._weighted(x, start) > self._vtol))
        )
        total = self.system.n_nodes * self.grid.dim  # the global DOF count, already known
        if self.grid.comm.rank == 0:
            print(
                f"  step {self.step_index + 1}, F0 iteration {iteration}: "
                f"max {'phi ' if self._weight is not None else ''}|dv| = "
                f"{change:.3e} m/s (tolerance {self._vtol:.3e}; {above} of {total} DOFs above)"
                f"{', walls changed' if moved_walls else ''}",
                flush=True,
            )

    def _update_active_set(self) -> bool:
        """Hold separating components that move into their wall, release those pulled away.
        Returns whether anything changed on any rank. Collective."""
        if not self.grid.comm.allreduce(bool(np.any(self._sign)), op=MPI.LOR):
            return False
        r = self.potential.reaction_at(self._X, self._G)
        x, s = self._X.getArray(), self._sign
        separating = s != 0
        enter = separating & ~self._held & (s * x > self._vtol)
        leave = separating & self._held & ~self._wall_held & (s * r > 0.0)
        changed = bool(enter.any() or leave.any())
        if self.grid.comm.allreduce(changed, op=MPI.LOR):
            self._held = (self._held | enter) & ~leave
            x[self._held] = 0.0
            self.potential.set_fixed(self._held)
            return True
        return False

    def _start_lower(self, v_star: np.ndarray) -> None:
        """Without an F₀ loop E is one function for the whole step: start Newton from whichever
        of v* + Δt ā and v* has the lower E (a stiff body's ā flips sign as it rings: metal2d
        at E = 1e10 took 3× the Newton steps from ā alone). Collective."""
        x = self._X.getArray()
        extrapolated = x.copy()
        e_extrapolated = self.potential.objective(self.snes, self._X)
        x[:] = v_star
        x[self._held] = 0.0
        if e_extrapolated < self.potential.objective(self.snes, self._X):
            x[:] = extrapolated

    def _solve(self, dt: float, guess: InitialGuess) -> None:
        """Minimize E inside the F₀ loop; leave the solved velocities in ``self._mom``.

        Each F₀ iteration is one full SNES solve (``nesting = "solve"``) or one Newton step
        (``"newton"``); its result Φ(v_j) is mixed with earlier ones (``anderson_depth``)."""
        v_star = self._predict(dt, guess)
        self.potential.begin(
            self.particles, self._material_groups(), dt, v_star, self._held, self._v_light
        )
        if guess == "previous" and not self.relaxed:
            self._start_lower(v_star)
        cap = self.settings.max_fixed_point_iterations
        self._one_newton = self.relaxed and self.settings.nesting == "newton"
        if self.relaxed:
            self.potential.expand(self.potential.deform(self._X))
        self._anderson.reset()
        x = self._X.getArray()
        last_change = previous_change = None
        for iteration in range(1, cap + 1):
            start = x.copy()
            self._minimize()
            moved_walls = self._update_active_set()
            self.stats["fixed_point"] += 1
            if not self.relaxed:
                if not moved_walls:
                    break
                continue
            change = self._change(x, start)
            if self._one_newton and self.snes.getIterationNumber() > 0:
                # a shortened Newton step moves x less than it has to go
                change = max(change, self._newton_step())
            if last_change:
                self.contraction.append(change / last_change)
            previous_change, last_change = last_change, change
            if self._monitor:
                self._print_iteration(iteration, x, start, change, moved_walls)
            if change <= self._vtol and not moved_walls:
                break
            if moved_walls or (previous_change and change > 2.0 * previous_change):
                self._anderson.reset()  # the map changed, or mixing overshot: restart plain
            else:
                x[:] = self._anderson.mix(start, x, self.system.dof_mass)
                x[self._held] = 0.0
            self.potential.expand(self.potential.deform(self._X))
        else:
            raise StepFailure(
                f"the F0 fixed-point loop reached its cap of {cap} iterations "
                f"(last {'volume-weighted ' if self._weight is not None else ''}velocity change "
                f"{last_change:.3g} m/s, tolerance {self._vtol:.3g} m/s)"
                if self.relaxed
                else f"the separating-wall active set did not settle in {cap} solves"
            )
        self.fixed_point_counts.append(iteration)
        if self.settings.initial_guess == "previous":
            self._record_acceleration(x, v_star, dt)
        self.system.to_grid(self._X, self._mom, self._v_light)
        self.walls.apply(self.grid.global_view(self._mom))  # friction; constraints already hold

    # ------------------------------------------------------------------------------ step
    def step(self, dt: float) -> None:
        """Advance by ``dt``, retrying failed steps with Δt halved. Collective."""
        self._advance(dt, 0, self.settings.initial_guess)
        self.step_index += 1
        self.stats["steps"] += 1

    def _advance(self, dt: float, depth: int, guess: InitialGuess) -> None:
        """One step of ``dt`` from ``guess``. A failure retries it once from v* (``"inertial"``)
        when it started from the previous acceleration (an impact reverses it), then as two
        steps of Δt/2 from v*, nested up to ``max_cutbacks``."""
        with log.stage(log.P2G):
            self._momentum_p2g()
        try:
            with log.stage(log.SOLVE):
                self._solve(dt, guess)
            with log.stage(log.G2P):
                # a converged solve left the acceleration on the grid (``_record_acceleration``)
                recorded = self.settings.initial_guess == "previous"
                self._g2p_within_grid(dt, self._acc_local if recorded else None)
        except PETSc.Error as exc:  # a PETSc failure, not a convergence one: no retry
            raise SimulationError(
                f"step {self.step_index + 1}: PETSc failed inside the implicit solve at "
                f"dt = {dt:g} s: {petsc_reason(exc)}; rerun with -snes_view or -ksp_view for "
                f"its settings"
            ) from exc
        except StepFailure as failure:
            if guess == "previous":
                self._log_retry(failure, "from v* (initial_guess = inertial)")
                self.stats["inertial_retries"] += 1
                self._advance(dt, depth, "inertial")
                return
            if depth >= self.settings.max_cutbacks:
                raise SimulationError(
                    f"step {self.step_index + 1}: {failure} at dt = {dt:g} s after "
                    f"{depth} cutback(s) (integrator.max_cutbacks = {self.settings.max_cutbacks})"
                ) from None
            self._log_retry(failure, f"with dt = {dt / 2:g} s")
            self.stats["cutbacks"] += 1
            self._advance(dt / 2, depth + 1, "inertial")
            self._advance(dt / 2, depth + 1, "inertial")
            return
        with log.stage(log.G2P):
            self._return_map()
        with log.stage(log.MIGRATION):
            self._check_domain(dt)
            self._migrate()

    def _g2p_within_grid(self, dt: float, accel: PETSc.Vec | None) -> None:
        """G2P, unless it would move a particle off the grid: a converged solve whose
        velocities do (metal2d_stiff from ā, snow2d's network energy after a failed linear
        solve, at 10⁴–10⁵ m/s) found a spurious fixed point, so the particles are put back
        and the step fails like a diverged one (``StepFailure``). Each particle moves by at
        most Δt max_i |v_ia| along axis a (G2P's weights are convex), so the particles are
        copied first only where one is that close to the grid's margin. Collective."""
        grid, p = self.grid, self.particles
        speed = self.system.max_speed(self._mom)  # walls' friction added none on empty nodes
        reach = np.empty_like(speed)
        grid.comm.Allreduce(speed, reach, op=MPI.MAX)
        reach *= dt
        lo, hi = 0.5 * grid.dx, np.asarray(grid.size) - 0.5 * grid.dx
        near = bool(np.any(~((p.x - reach >= lo) & (p.x + reach < hi))))  # NaN reach: near
        saved = None
        if grid.comm.allreduce(near, op=MPI.LOR):
            saved = {k: getattr(p, k).copy() for k in ("x", "v", "C", "F", "accel")}
        self._g2p(dt, accel)
        if saved is None:
            return
        n_bad = grid.comm.allreduce(count_outside(p.x, lo, hi, p.id)[0], op=MPI.SUM)
        if n_bad == 0:
            return
        for k, a in saved.items():
            getattr(p, k)[:] = a
        raise StepFailure(
            f"the solved velocities (up to {reach.max() / dt:.3g} m/s) move {n_bad} particle(s) "
            f"off the grid"
        )

    def _log_retry(self, failure: StepFailure, how: str) -> None:
        """Say on rank 0's stderr why the current step is retried, and how."""
        self._say(f"step {self.step_index + 1}: {failure}; retrying {how}")

    def _say(self, line: str) -> None:
        """``pnetsim: line`` on rank 0's stderr (warnings and retries; no communication)."""
        if self.grid.comm.rank == 0:
            print(f"pnetsim: {line}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------------------ protocol
    def continue_from(self, previous: ImplicitIntegrator) -> None:
        """The step count, the counters ``progress_info`` and the bench read, and the tolerance
        and solver warnings (given once a run)."""
        super().continue_from(previous)
        self.stats, self._reported = dict(previous.stats), dict(previous._reported)
        self.tolerance_warnings = list(previous.tolerance_warnings)
        self.solver_warning = previous.solver_warning
        self._solver_checked = previous._solver_checked
        self.fixed_point_counts = list(previous.fixed_point_counts)

    def progress_info(self) -> str:
        """Mean F₀ iterations (and the most in one step), Newton iterations and KSP iterations
        per step since last call, and (network energies) the fraction of particles outside the
        training ranges at the last expansion point. Collective."""
        outside = sum(e.outside for e in self.energies if e.relaxed and e.network is not None)
        comm = self.grid.comm
        outside = comm.allreduce(outside, op=MPI.SUM) / max(
            comm.allreduce(len(self.particles), op=MPI.SUM), 1
        )
        new = {k: self.stats[k] - self._reported[k] for k in self.stats}
        self._reported = dict(self.stats)
        most = max(self.fixed_point_counts, default=0)
        self.fixed_point_counts.clear()
        steps = max(new["steps"], 1)
        text = (
            f"per step: fixed-point {new['fixed_point'] / steps:.1f} (max {most}), "
            f"newton {new['newton'] / steps:.1f}, ksp {new['ksp'] / steps:.0f}"
        )
        if new["cutbacks"]:
            text += f", cutbacks {new['cutbacks']}"
        if new["inertial_retries"]:
            text += f", retries from v* {new['inertial_retries']}"
        if new["robust_solves"]:
            text += f", robust linear retries {new['robust_solves']}"
        if outside > 0:
            text += (
                f", WARNING {100 * outside:.2g} % of particles outside the model's training range "
                f"(NN = psi there)"
            )
        return text

    def destroy(self) -> None:
        for vec in (
            self._vol, self._vol_local, self._acc_mom, self._acc_mom_local, self._acc,
            self._acc_local,
        ):  # fmt: skip
            vec.destroy()
        for obj in (self._X, self._G):
            if obj is not None:
                obj.destroy()
        self.snes.destroy()
        self._robust_ksp.destroy()
        self.potential.destroy()
        if self._operator is not None:
            self._operator.close()
        self.system.destroy()
        super().destroy()


def _energy_for(
    name: str, model: ConstitutiveModel, config: EnergyConfig, regularize: str = "plastic"
):
    """The energy the solver minimizes for one material (``energy`` and ``mu_s`` keys)."""
    if not model.is_plastic:
        return ElasticEnergy(model)
    if config.condensed:
        return CondensedEnergy(model)
    network = None
    if config.network is not None:
        from pnetsim.nn import load_energy

        try:
            network = load_energy(config.network, model)
        except PnetsimError as exc:
            raise SceneError(f"materials.{name}.energy", str(exc)) from None
    mu_s = model.mu if config.mu_s is None else config.mu_s
    return RelaxedEnergy(model, mu_s, network, regularize=regularize)
