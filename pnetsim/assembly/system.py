"""The Newton system on the active grid DOFs: every velocity component of every node whose mass
is not negligible.

Empty nodes of a mostly empty box would be most of the unknowns (and of GAMG's work), so they
are left out: the unknown vector holds the d components of each node with ``m_i > ε m_max``
(``NEGLIGIBLE_MASS``), owned nodes in the DMDA's order, numbered contiguously per rank. The
*light* nodes, 0 < m_i ≤ ε m_max, are no unknowns either: the solve gives them a prescribed
velocity (their predicted one, ``to_grid``). Constrained components (walls) stay
in the system as identity rows (``assembly.hessian.constrain_values``), so the layout depends
on the active node set only. The matrix and its COO pattern are rebuilt only when that set
changes, and for a matrix-free solve (``assembled = False``, ``assembly.operator``) only when
``matrix`` asks for them (a moving body changes the set every step: the COO indices are
compiled and in row order, which PETSc's preallocation need not sort;
``bench/assembly_bench.py`` times a rebuild).
The Hessian is accumulated straight into the COO value array ``values``.

``to_grid`` and ``from_grid`` move vectors between this layout and the DMDA's. Collective:
``update``.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from pnetsim.assembly.hessian import (
    accumulate_hessian,
    center_offset,
    constrain_values,
    coo_indices,
    n_offsets,
    pair_pattern,
    pair_runs,
)
from pnetsim.assembly.stencil import block_strides
from pnetsim.grid import Grid

#: ε: a node is an unknown only if its mass exceeds ε times the heaviest node's. A lighter one
#: sits at a far corner of a lone particle's stencil (weight ≲ 1e-9): it carries no momentum
#: to speak of, but its rows are singular in floating point. Kept as unknowns, such nodes in a
#: 3D snowball's powder front (4e-16 kg against a median 1e-4 kg) made the inode block SOR
#: of both GAMG solvers fail with a zero pivot (KSP DIVERGED_PCSETUP_FAILED) at every Δt.
NEGLIGIBLE_MASS = 1e-10


@nb.njit(cache=True)
def _number_slots(ghost_index, ghost_mass, node_slot, slot_global, slot_mass) -> int:
    """One pass over the ghosted block: ``node_slot`` ← each node's slot (its rank among the
    nodes with a global index ≥ 0, in block order) or −1; per slot its global index and mass.
    Returns the slot count."""
    n = 0
    for k in range(ghost_index.shape[0]):
        if ghost_index[k] >= 0.0:
            node_slot[k] = n
            slot_global[n] = int(ghost_index[k])
            slot_mass[n] = ghost_mass[k]
            n += 1
        else:
            node_slot[k] = -1
    return n


class SlotExchange:
    """An active vector's values on this rank's *slots* (its active nodes in the ghosted block,
    ghosts included: ``ActiveSystem.node_slot``) and slot contributions summed back: one PETSc
    scatter between the active layout and a local vector of d values per slot. It costs
    O(slots), where the DMDA's global/local exchange costs O(grid nodes), most of them empty in
    a sparse box. Work vectors ``u`` (values at the slots) and ``f`` (contributions to add)."""

    def __init__(self, system: ActiveSystem) -> None:
        d = system.dim
        self.dim = d
        self.active = system.create_vec()
        n_slots = system.slot_global.shape[0]
        self.u = PETSc.Vec().createSeq(n_slots * d, bsize=d, comm=PETSc.COMM_SELF)
        self.f = self.u.duplicate()
        dofs = (system.slot_global[:, None] * d + np.arange(d)).ravel().astype(PETSc.IntType)
        index = PETSc.IS().createGeneral(dofs, comm=PETSc.COMM_SELF)
        self.scatter = PETSc.Scatter().create(self.active, index, self.u, None)
        index.destroy()

    def to_slots(self, x: PETSc.Vec | np.ndarray) -> np.ndarray:
        """``u`` ← the values of ``x`` (an active vector, or an array of its local values) at
        every slot; returned as ``(slots, d)``. Collective."""
        if not isinstance(x, PETSc.Vec):
            self.active.getArray()[:] = x
            x = self.active
        self.scatter.scatter(x, self.u, PETSc.InsertMode.INSERT, PETSc.ScatterMode.FORWARD)
        return self.u.getArray(readonly=True).reshape(-1, self.dim)

    def contributions(self) -> np.ndarray:
        """``f``, zeroed, as ``(slots, d)``: the kernels add into it."""
        self.f.zeroEntries()
        return self.f.getArray().reshape(-1, self.dim)

    def add_into(self, out: PETSc.Vec) -> None:
        """``out`` (active layout) ← the sum over ranks of ``f`` at each owned DOF. Collective."""
        out.zeroEntries()
        self.scatter.scatter(self.f, out, PETSc.InsertMode.ADD, PETSc.ScatterMode.REVERSE)

    def destroy(self) -> None:
        for obj in (self.active, self.u, self.f, self.scatter):
            obj.destroy()


class ActiveSystem:
    """Numbering of the active DOFs, the matrix on them and its COO value array."""

    def __init__(self, grid: Grid, assembled: bool = True) -> None:
        """``assembled = False``: build the matrix only on demand (``matrix``), for solves
        that apply the Hessian as an operator (``assembly.operator``)."""
        self.grid, self.assembled = grid, assembled
        self.dim = d = grid.dim
        self.comm: MPI.Comm = grid.comm
        self._index = grid.create_global(scalar=True)
        self._index_local = grid.create_local(scalar=True)
        self._mass_local = grid.create_local(scalar=True)
        ghost = grid.ghosted
        self.strides = block_strides(ghost.shape_czyx)
        self.origin = np.asarray(ghost.start, np.int64)
        self._shape_xyz = np.asarray(
            [b - a for a, b in zip(ghost.start, ghost.stop, strict=True)], np.int64
        )
        # Global node coordinates (columns x, y[, z]) of the owned nodes in their flat order,
        # and their flat index in the ghosted block.
        axes = [np.arange(a, b) for a, b in zip(grid.owned.start, grid.owned.stop, strict=True)]
        mesh = np.meshgrid(*reversed(axes), indexing="ij")  # z, y, x
        self._owned_xyz = np.stack([m.ravel() for m in reversed(mesh)], axis=1)
        self._owned_in_ghost = (self._owned_xyz - self.origin) @ self.strides
        self.n_nodes = self.n_local = 0  # nothing numbered before the first ``update``
        self.mat: PETSc.Mat | None = None
        self._slots: SlotExchange | None = None
        self._key: tuple[np.ndarray, np.ndarray] | None = None
        self._stale = True  # the matrix does not match the numbering
        self.rebuilds = 0
        self.center = center_offset(d)

    # --------------------------------------------------------------------------- numbering
    def update(self, mass: PETSc.Vec) -> bool:
        """Number the nodes with (non-negligible) mass in ``mass`` (DMDA scalar global vector);
        rebuild the matrix if the set changed (when ``assembled``). Return whether the set
        changed. Collective."""
        d = self.dim
        m_owned = mass.getArray(readonly=True)
        m_max = self.comm.allreduce(float(m_owned.max(initial=0.0)), op=MPI.MAX)
        heavy = m_owned > NEGLIGIBLE_MASS * m_max
        self.owned_nodes = np.flatnonzero(heavy)
        self.light_nodes = np.flatnonzero(~heavy & (m_owned > 0.0))
        n_local = self.owned_nodes.shape[0]
        start = self.comm.exscan(n_local) or 0
        self.n_nodes = self.comm.allreduce(n_local, op=MPI.SUM)
        self.n_local = n_local
        self.node_mass = m_owned[self.owned_nodes].copy()
        self.dof_mass = np.repeat(self.node_mass, d)  # M's diagonal in the active layout
        index = self._index.getArray()
        index[:] = -1.0
        index[self.owned_nodes] = start + np.arange(n_local)
        self.grid.scalar_da.globalToLocal(self._index, self._index_local)
        self.grid.scalar_da.globalToLocal(mass, self._mass_local)
        ghost_index = self._index_local.getArray(readonly=True)
        self.node_slot = np.empty(ghost_index.shape[0], np.int64)
        slot_global, slot_mass = np.empty_like(self.node_slot), np.empty(ghost_index.shape[0])
        n_slots = _number_slots(
            ghost_index, self._mass_local.getArray(readonly=True), self.node_slot, slot_global,
            slot_mass,
        )  # fmt: skip
        self.slot_global, self.slot_mass = slot_global[:n_slots].copy(), slot_mass[:n_slots].copy()
        self.slot_owned = np.zeros(self.slot_global.shape[0], bool)
        self.slot_owned[self.node_slot[self._owned_in_ghost[self.owned_nodes]]] = True
        changed = (
            self._key is None
            or not np.array_equal(self._key[0], self.node_slot)
            or not np.array_equal(self._key[1], self.slot_global)
        )
        if self.comm.allreduce(changed, op=MPI.LOR):
            self._key = (self.node_slot, self.slot_global)
            self._stale = True
            if self._slots is not None:
                self._slots.destroy()
                self._slots = None
            if self.assembled:
                self.matrix()
            return True
        return False

    def slots(self) -> SlotExchange:
        """The ``SlotExchange`` of the current numbering (built on first use). Collective."""
        if self._slots is None:
            self._slots = SlotExchange(self)
        return self._slots

    def matrix(self) -> PETSc.Mat:
        """The AIJ matrix on the current numbering, its COO pattern built if it is stale.
        Collective."""
        if self._stale:
            self._build_matrix()
            self._stale = False
            self.rebuilds += 1
        return self.mat

    def _build_matrix(self) -> None:
        d = self.dim
        n_local, n_global = self.n_local * d, self.n_nodes * d
        pi, po, pj = pair_pattern(self.node_slot, self._shape_xyz)
        self.run_start, self.pair_local = pair_runs(pi, po, self.slot_global.shape[0], n_offsets(d))
        self.po, self.pj = po.astype(np.uint8), pj.astype(np.int32)  # offsets < 5³ < 256
        del pi, po, pj
        self.n_pairs = self.pj.shape[0]
        rows = np.empty(self.n_pairs * d * d, PETSc.IntType)
        cols = np.empty_like(rows)
        coo_indices(self.slot_global, self.run_start, self.pj, d, rows, cols)
        if self.mat is not None:
            self.mat.destroy()
        mat = PETSc.Mat().create(comm=self.comm)
        mat.setSizes(((n_local, n_global), (n_local, n_global)), bsize=d)
        mat.setType(PETSc.Mat.Type.AIJ)
        mat.setPreallocationCOO(rows, cols)
        mat.setOption(PETSc.Mat.Option.SPD, True)
        coords = PETSc.Vec().createMPI((n_local, n_global), bsize=d, comm=self.comm)
        coords.getArray()[:] = (self._owned_xyz[self.owned_nodes] * self.grid.dx).ravel()
        nullspace = PETSc.NullSpace().createRigidBody(coords)
        mat.setNearNullSpace(nullspace)
        nullspace.destroy()
        coords.destroy()
        self.mat = mat
        del rows, cols
        self.values = np.zeros(self.n_pairs * d * d)

    # --------------------------------------------------------------------------- vectors
    def create_vec(self) -> PETSc.Vec:
        vec = PETSc.Vec().createMPI(
            (self.n_local * self.dim, self.n_nodes * self.dim), bsize=self.dim, comm=self.comm
        )
        return vec

    def to_grid(
        self, x: PETSc.Vec | np.ndarray, grid_vec: PETSc.Vec, light: np.ndarray | None = None
    ) -> None:
        """DMDA global vector ← active vector; ``light`` (``(len(light_nodes), d)``) on the
        light nodes, zero on those and on empty ones without it."""
        values = x.getArray(readonly=True) if isinstance(x, PETSc.Vec) else x
        g = grid_vec.getArray().reshape(-1, self.dim)
        g[:] = 0.0
        g[self.owned_nodes] = values.reshape(-1, self.dim)
        if light is not None:
            g[self.light_nodes] = light

    def max_speed(self, grid_vec: PETSc.Vec) -> np.ndarray:
        """Per axis, the largest |v_ia| on this rank's active and light nodes of a DMDA global
        vector that ``to_grid`` wrote (its other nodes are zero): O(nodes with mass), where
        a pass over the whole vector is O(grid nodes), 18 ms per step on snow3d's 0.6 M."""
        g = grid_vec.getArray(readonly=True).reshape(-1, self.dim)
        out = np.zeros(self.dim)
        for nodes in (self.owned_nodes, self.light_nodes):
            if nodes.size:
                np.maximum(out, np.abs(g[nodes]).max(axis=0), out=out)
        return out

    def from_grid(self, grid_vec: PETSc.Vec, out: np.ndarray) -> None:
        """Active array ``out`` (n_local·d) ← the active nodes of a DMDA global vector."""
        g = grid_vec.getArray(readonly=True).reshape(-1, self.dim)
        out.reshape(-1, self.dim)[:] = g[self.owned_nodes]

    def slot_fixed(self, fixed_owned: np.ndarray) -> np.ndarray:
        """Per-slot constraint flags ``(slots, d)`` from flags on the owned active nodes
        (through the slot exchange: O(slots), not O(grid nodes)). Collective."""
        return self.slots().to_slots(np.asarray(fixed_owned, np.float64).ravel()) > 0.5

    # --------------------------------------------------------------------------- matrix
    def assemble(
        self,
        Hq: np.ndarray,
        Fn: np.ndarray,
        vol0: np.ndarray,
        dt: float,
        x: np.ndarray,
        fixed_slots: np.ndarray,
    ) -> None:
        """Matrix ← M + Σ_q of the particles' Hessian blocks (``Hq`` = ∂²Ψ/∂F² per particle,
        ``hessian.accumulate_hessian``) with identity rows on ``fixed_slots``."""
        self.values[:] = 0.0
        accumulate_hessian(
            Hq,
            Fn,
            vol0,
            dt,
            x,
            self.grid.inv_dx,
            self.origin,
            self.strides,
            self.node_slot,
            self.pair_local,
            self.run_start,
            self.values,
        )
        constrain_values(
            self.values,
            self.run_start,
            self.po,
            self.pj,
            self.center,
            fixed_slots,
            self.slot_mass,
            self.slot_owned,
            self.dim,
        )
        self.mat.setValuesCOO(self.values, addv=PETSc.InsertMode.INSERT_VALUES)
        self.mat.assemble()

    def destroy(self) -> None:
        for obj in (self._index, self._index_local, self._mass_local):
            obj.destroy()
        if self.mat is not None:
            self.mat.destroy()
        if self._slots is not None:
            self._slots.destroy()
