"""The background grid: a PETSc DMDA with uniform coordinates.

Nodes sit at ``x_i = i Δx`` for ``i = 0 … cells`` per axis over the box ``[0, size]``.
The velocity DM has ``dof = dim``; a scalar twin (same layout, ``dof = 1``) holds masses.
The stencil is a box of width 2 because quadratic B-splines couple nodes up to 2 apart, which
is also the ghost width P2G needs: a particle whose base cell ``b`` (``b = ⌊x/Δx − ½⌋``) is owned
touches nodes ``b … b+2``. The rank that owns node ``b`` owns the particle.

Grid arrays handed to kernels are numpy views in C order ``[z, y, x, component]`` (PETSc's
layout: dof fastest, then x, y, z) together with the global index of their first node.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np
from petsc4py import PETSc

from pnetsim.petsc_options import configure

STENCIL_WIDTH = 2


@nb.njit(cache=True)
def _owner_ranks(x, inv_dx, node_owner, nodes, stride, out):
    """out[q] = Σ_a stride[a] · node_owner[a, clamp(⌊x_qa/Δx − ½⌋, 0, nodes_a − 1)]."""
    for q in range(x.shape[0]):
        rank = 0
        for a in range(x.shape[1]):
            f = x[q, a] * inv_dx - 0.5
            n = 0
            if f >= 1.0:  # False for NaN, which goes to node 0
                n = min(math.floor(f), nodes[a] - 1)
            rank += stride[a] * node_owner[a, n]
        out[q] = rank


@dataclass(frozen=True)
class Box:
    """A block of nodes: global ``start`` and ``stop`` per axis, in x, y, z order."""

    start: tuple[int, ...]
    stop: tuple[int, ...]

    @property
    def shape_czyx(self) -> tuple[int, ...]:
        """Array shape of the block in C order (z, y, x)."""
        return tuple(b - a for a, b in zip(reversed(self.start), reversed(self.stop), strict=True))


class Grid:
    """A distributed uniform grid over ``[0, size]`` with spacing ``dx``.

    ``proc_sizes`` (per axis, ``PETSc.DECIDE`` or a count) is the process grid PETSc starts
    from, and ``ownership_ranges`` (per axis, the node count of each process slab) where the
    cuts fall; left out, PETSc cuts each axis into near-equal slabs. The options
    ``-da_processors_x/y/z`` override ``proc_sizes``. Collective: construction.
    """

    def __init__(
        self,
        cells: Sequence[int],
        dx: float,
        comm: PETSc.Comm | None = None,
        options_prefix: str | None = None,
        proc_sizes: Sequence[int] | None = None,
        ownership_ranges: Sequence[Sequence[int]] | None = None,
    ) -> None:
        self.dim = len(cells)
        if self.dim not in (2, 3):
            raise ValueError(f"grid dimension must be 2 or 3, got {self.dim}")
        self.cells = tuple(int(c) for c in cells)
        self.dx = float(dx)
        self.inv_dx = 1.0 / self.dx
        self.nodes = tuple(c + 1 for c in self.cells)
        comm = comm or PETSc.COMM_WORLD
        if ownership_ranges is not None:
            ownership_ranges = tuple(tuple(int(n) for n in r) for r in ownership_ranges)
            proc_sizes = [len(r) for r in ownership_ranges]
        procs = list(proc_sizes) if proc_sizes is not None else [PETSc.DECIDE] * self.dim
        da = PETSc.DMDA().create(
            dim=self.dim,
            dof=self.dim,
            sizes=self.nodes,
            proc_sizes=procs,
            stencil_type=PETSc.DMDA.StencilType.BOX,
            stencil_width=STENCIL_WIDTH,
            boundary_type=(PETSc.DM.BoundaryType.NONE,) * self.dim,
            ownership_ranges=ownership_ranges,
            comm=comm,
            setup=False,
        )
        if options_prefix:
            da.setOptionsPrefix(options_prefix)
        ranks = da.getComm().getSize()
        hint = f"check the -da_* options and the {ranks} rank(s) against {self.nodes} nodes"
        configure(da.setFromOptions, "grid", hint)  # -da_processors_x/y/z, -da_view, ...
        configure(da.setUp, "grid", hint)
        size = [c * self.dx for c in self.cells]
        bounds = [v for s in size for v in (0.0, s)]
        da.setUniformCoordinates(*bounds)
        self.da = da
        self.scalar_da = da.duplicate(dof=1)
        self.comm = da.getComm().tompi4py()

        self.owned = Box(*zip(*da.getRanges(), strict=True))
        self.ghosted = Box(*zip(*da.getGhostRanges(), strict=True))
        # Owner lookup tables: per axis, the process coordinate owning each node (padded with
        # the last owner), the node counts, and the rank strides (x fastest).
        ranges = self.ownership_ranges = tuple(
            tuple(int(n) for n in r) for r in da.getOwnershipRanges()
        )
        self.proc_sizes = tuple(len(r) for r in ranges)
        self.options_prefix = options_prefix
        self._node_owner = np.zeros((self.dim, max(self.nodes)), np.int64)
        for axis, counts in enumerate(ranges):
            owner = np.repeat(np.arange(len(counts)), counts)
            self._node_owner[axis] = np.pad(owner, (0, max(self.nodes) - len(owner)), mode="edge")
        self._nodes = np.asarray(self.nodes, np.int64)
        self._proc_stride = np.cumprod([1, *[len(r) for r in ranges[:-1]]]).astype(np.int64)

    # ----------------------------------------------------------------------------- ownership
    @property
    def size(self) -> tuple[float, ...]:
        return tuple(c * self.dx for c in self.cells)

    def owner_ranks(self, x: np.ndarray) -> np.ndarray:
        """Rank owning each particle (the owner of its base node), ``(N,)`` int64.

        Positions outside the grid (or NaN) map to the nearest rank; the domain check reports
        them. DMDA numbers processes with x fastest: ``rank = px + Px (py + Py pz)``.
        """
        out = np.empty(x.shape[0], np.int64)
        _owner_ranks(x, self.inv_dx, self._node_owner, self._nodes, self._proc_stride, out)
        return out

    def base_nodes(self, x: np.ndarray) -> np.ndarray:
        """Each particle's base node per axis, ``(N, dim)`` int64: ``⌊x/Δx − ½⌋`` clamped to
        the grid (NaN to 0), the node whose owner owns the particle (``owner_ranks``)."""
        f = x * self.inv_dx - 0.5
        n = np.floor(np.where(f >= 1.0, f, 0.0))  # False for NaN, which goes to node 0
        return np.minimum(n, self._nodes - 1).astype(np.int64)

    def owns(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask of the particles this rank owns."""
        return self.owner_ranks(x) == self.comm.rank

    # ----------------------------------------------------------------------------- vectors
    def create_global(self, scalar: bool = False) -> PETSc.Vec:
        return (self.scalar_da if scalar else self.da).createGlobalVec()

    def create_local(self, scalar: bool = False) -> PETSc.Vec:
        return (self.scalar_da if scalar else self.da).createLocalVec()

    def view(self, vec: PETSc.Vec, box: Box, dof: int) -> np.ndarray:
        """Writable numpy view of ``vec`` as ``[z, y, x(, c)]`` over ``box``."""
        shape = box.shape_czyx + ((dof,) if dof > 1 else ())
        return vec.getArray().reshape(shape)

    def local_view(self, vec: PETSc.Vec, dof: int | None = None) -> np.ndarray:
        return self.view(vec, self.ghosted, self.dim if dof is None else dof)

    def global_view(self, vec: PETSc.Vec, dof: int | None = None) -> np.ndarray:
        return self.view(vec, self.owned, self.dim if dof is None else dof)

    def destroy(self) -> None:
        self.scalar_da.destroy()
        self.da.destroy()
