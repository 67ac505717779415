"""A run: scene → grid and particles → time loop with frames and checkpoints.

The library API behind ``pnetsim run``. Collective on ``comm``: every rank constructs and
runs a ``Simulation``; output is written in parallel (see ``pnetsim.io``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

import pnetsim
from pnetsim import log
from pnetsim.boundary import Walls
from pnetsim.config import Scene
from pnetsim.constitutive.model import STATE_FIELDS
from pnetsim.errors import SceneError, SimulationError
from pnetsim.grid import Grid
from pnetsim.integrators import Integrator, integrator_class
from pnetsim.io import GridBlock, ParticleFile, read_checkpoint, write_checkpoint
from pnetsim.io.rundir import CHECKPOINT_FILE, PARTICLES_FILE, prepare_run_dir
from pnetsim.particles import ParticleSet
from pnetsim.partition import balance, imbalance, process_grid, rebalance_threshold
from pnetsim.progress import Progress
from pnetsim.sampling import sample_particles


def grid_for_scene(scene: Scene, comm: MPI.Comm = MPI.COMM_WORLD) -> Grid:
    """The scene's DMDA, split across gravity and the bodies' travel
    (``pnetsim.partition.process_grid``), with PETSc's uniform cuts. Collective."""
    procs = process_grid(scene, comm.size)
    return Grid(scene.domain.cells, scene.domain.dx, comm=comm, proc_sizes=procs)


def distribute(scene: Scene, comm: MPI.Comm = MPI.COMM_WORLD) -> tuple[Grid, ParticleSet, int]:
    """The scene's grid with cuts of equal particle work (``pnetsim.partition.balance``),
    this rank's particles of its bodies, and the global particle count. Collective."""
    grid = grid_for_scene(scene, comm)
    particles, n_total = sample_particles(scene, grid)
    grid, particles = balance(grid, particles)
    return grid, particles, n_total


@dataclass(frozen=True)
class TimeStepping:
    """Steps of ``dt``, each made of ``substeps`` integrator steps (the integrator's limits)."""

    dt: float
    substeps: int

    @classmethod
    def for_scene(cls, scene: Scene) -> TimeStepping:
        return cls(*integrator_class(scene.integrator.type).time_stepping(scene))


class Simulation:
    """Owns the grid, the particles and the integrator of one run.

    Everything that can refuse the run is built before the output directory is touched; a new
    run then prepares ``out_dir`` (``pnetsim.io.rundir.prepare_run_dir``: ``force`` replaces
    pnetsim's files of an earlier run, nothing else), and a start that fails after that
    removes what it created.
    """

    def __init__(
        self,
        scene: Scene,
        out_dir: Path,
        comm: MPI.Comm = MPI.COMM_WORLD,
        restart: bool = False,
        progress: str = "auto",
        force: bool = False,
    ) -> None:
        self.scene, self.comm, self.out_dir = scene, comm, Path(out_dir)
        self.stepping = TimeStepping.for_scene(scene)
        self.rebalance_at = rebalance_threshold()
        self.grid = grid_for_scene(scene, comm)
        self.models = [scene.materials[name] for name in scene.material_names]
        self.time, self.step, self.frame = 0.0, 0, 0
        self.outputs = 0  # scheduled frames written: the next is due at outputs · interval
        #: (step, time) of the checkpoint on disk, the state a failed step's message points to
        self.checkpointed: tuple[int, float] | None = None
        self.frame_time = 0.0  # of the last frame written
        if restart:
            particles = self._restore()
        else:
            particles, self.n_total = sample_particles(scene, self.grid)
            if self.n_total == 0:
                raise SceneError(
                    "bodies", "the bodies contain no particles (too small for the lattice)"
                )
        self.grid, particles = balance(self.grid, particles)
        self._build_integrator(particles)
        # Its failure messages name steps counted from the run's start, not the restart's.
        self.integrator.step_index = self.step * self.stepping.substeps
        # Nothing above touches the output directory; from here on, a failure undoes this run's.
        run_dir = None if restart else prepare_run_dir(self.out_dir, comm, force=force)
        try:
            self.file = ParticleFile(
                self.out_dir / PARTICLES_FILE,
                comm,
                scene.dim,
                self.n_total,
                attrs=self._file_attrs(),
                mode="a" if restart else "w",
            )
            if restart:
                self.file.truncate_after(self.step)
            self.progress = Progress(scene.end_time, self.time, comm.rank == 0, mode=progress)
        except BaseException:
            if run_dir is not None:
                run_dir.discard(comm)
            raise

    @property
    def particles(self) -> ParticleSet:
        """This rank's particles (they change identity when migration reshuffles them)."""
        return self.integrator.particles

    def _file_attrs(self) -> dict:
        s = self.scene
        return {
            "dim": s.dim,
            "dx": s.domain.dx,
            "cells": np.asarray(s.domain.cells),
            "domain_size": np.asarray(s.domain.size),
            "scene": s.source,
            "title": s.title,
            "materials": np.asarray(s.material_names, dtype=object),
            "state_fields": np.asarray(STATE_FIELDS, dtype=object),
            "pnetsim_version": pnetsim.__version__,
            "ranks": self.comm.size,
        }

    # ------------------------------------------------------------------------- checkpoints
    def _checkpoint(self) -> None:
        meta = {
            "step": self.step,
            "time": self.time,
            "frame": self.frame,
            "outputs": self.outputs,
            "dx": self.scene.domain.dx,
            "cells": np.asarray(self.scene.domain.cells),
            "scene": self.scene.source,
        }
        write_checkpoint(
            self.out_dir / CHECKPOINT_FILE, self.comm, self.particles, self.n_total, meta
        )
        self.checkpointed = (self.step, self.time)

    def _restore(self) -> ParticleSet:
        path = self.out_dir / CHECKPOINT_FILE
        if not path.exists():
            raise SimulationError(f"cannot restart: {path} does not exist")
        meta, particles = read_checkpoint(path, self.comm, self.grid.owns)
        if (
            float(meta["dx"]) != self.scene.domain.dx
            or tuple(meta["cells"]) != self.scene.domain.cells
        ):
            raise SceneError("domain", f"does not match the checkpoint in {path} (different grid)")
        self.step, self.time, self.frame = (
            int(meta["step"]),
            float(meta["time"]),
            int(meta["frame"]),
        )
        self.outputs = int(meta["outputs"])
        self.n_total = self.comm.allreduce(len(particles), op=MPI.SUM)
        self.checkpointed = (self.step, self.time)
        return particles

    def _resume_hint(self) -> str:
        """Where a run stopped by a failed step can go on from: its last good checkpoint (the
        failed step wrote none, so the one on disk is), or the frames if it has none yet."""
        if self.checkpointed is None:
            return (
                f"no checkpoint yet (one is written every {self.scene.output.checkpoint_every} "
                f"frames); {self.out_dir / PARTICLES_FILE} holds its frames up to t = "
                f"{self.frame_time:g} s"
            )
        step, time = self.checkpointed
        return (
            f"the last good checkpoint is {self.out_dir / CHECKPOINT_FILE} (step {step}, "
            f"t = {time:g} s): `pnetsim run <scene> --restart {self.out_dir}` resumes from it"
        )

    def _warn_unused_options(self) -> None:
        """Name the PETSc options the solvers left unread (mistyped, or for a solver this run
        does not have, such as GAMG's on a matrix-free Newton system) as soon as they have
        read theirs: PETSc's own report (``-options_left``) comes only at exit, after a batch
        job's hours. Left to that report: ``-options_left`` and the integrator's late ones."""
        opts = PETSc.Options()
        late = (*self.integrator.late_option_prefixes, "options_left")
        unused = sorted(
            name for name in opts.getAll() if not name.startswith(late) and not opts.used(name)
        )
        if unused and self.comm.rank == 0:
            names = ", ".join(f"-{name}" for name in unused)
            print(
                f"pnetsim: WARNING: step {self.step}: no solver of this run read the PETSc "
                f"option(s) {names} (mistyped, or for a solver it does not have); the run goes "
                f"on without them",
                file=sys.stderr,
                flush=True,
            )

    # ------------------------------------------------------------------------- output
    @property
    def next_output(self) -> float:
        return self.outputs * self.scene.output.interval

    def _build_integrator(self, particles: ParticleSet) -> None:
        """The walls and the integrator on ``self.grid``. Collective."""
        scene = self.scene
        self.walls = Walls(self.grid, scene.boundary, scene.domain.wall_cells)
        self.integrator: Integrator = integrator_class(scene.integrator.type).from_scene(
            scene, self.grid, particles, self.walls
        )

    def _rebalance(self) -> str:
        """Where the busiest rank's work exceeds ``rebalance_at`` times the mean, re-cut the
        grid at the particles' quantiles (``partition.balance``) and rebuild the walls and the
        integrator on it (the particles carry the state from step to step; ``continue_from``
        the run's record). Returns the frame line's note of it, or "". Collective."""
        if not self.rebalance_at or self.comm.size == 1:
            return ""
        before = imbalance(self.grid, self.particles)
        if before <= self.rebalance_at:
            return ""
        previous = self.integrator
        grid, particles = balance(self.grid, previous.particles)
        if grid is self.grid:  # the cuts are already at the quantiles
            return ""
        previous.destroy()  # its vectors held the old grid, which balance destroyed
        self.grid = grid
        self._build_integrator(particles)
        self.integrator.continue_from(previous)
        return f"re-cut: busiest rank {before:.2f} -> {imbalance(grid, particles):.2f} x mean"

    def _write_frame(self, scheduled: bool = True, rebalance: bool = False) -> None:
        """Write the frame, then (``rebalance``) re-cut the grid if it is due, and print the
        frame line, with the re-cut's note."""
        with log.stage(log.OUTPUT):
            block = None
            if self.scene.output.grid_mass:
                block = GridBlock(
                    values=np.ascontiguousarray(self.integrator.grid_mass()),
                    start=self.grid.owned.start,
                    global_shape=self.grid.nodes,
                )
            self.file.write_frame(self.frame, self.time, self.step, self.particles, grid_mass=block)
            self.frame_time = self.time
        info = self.integrator.progress_info()  # of the steps since the last frame
        note = self._rebalance() if rebalance else ""
        self.progress.frame(
            self.frame,
            self.time,
            self.step,
            str(self.out_dir / PARTICLES_FILE),
            info="; ".join(filter(None, (info, note))),
        )
        self.frame += 1
        self.outputs += scheduled

    # ------------------------------------------------------------------------- loop
    def run(self, max_steps: int | None = None) -> None:
        """Step to the scene's end time (or ``max_steps`` steps). Collective."""
        dt, sub = self.stepping.dt, self.stepping.substeps
        eps = 1e-9 * dt
        t_start, step_start = self.time, self.step
        if self.frame == 0:
            self._write_frame()
        end_step = step_start + (
            max_steps
            if max_steps is not None
            else max(0, round((self.scene.end_time - t_start) / dt))
        )
        wrote_last = True
        unchecked = True  # the PETSc options nobody read
        while self.step < end_step:
            try:
                for _ in range(sub):
                    self.integrator.step(dt / sub)
            except SimulationError as exc:  # raised on every rank alike
                raise SimulationError(f"{str(exc).rstrip('.')}; {self._resume_hint()}") from exc
            self.step += 1
            self.time = t_start + (self.step - step_start) * dt
            if unchecked and self.integrator.options_read:
                self._warn_unused_options()
                unchecked = False
            self.progress.step(self.time, self.step)
            wrote_last = False
            if self.time >= self.next_output - eps:
                self._write_frame(rebalance=True)
                wrote_last = True
                if self.frame % self.scene.output.checkpoint_every == 0:
                    self._checkpoint()
        if not wrote_last:
            self._write_frame(scheduled=False)
        self._checkpoint()

    def close(self) -> None:
        self.file.close()
        self.integrator.destroy()
        self.grid.destroy()
