"""Particles as a struct of arrays, one set per MPI rank.

Every rank holds the particles whose base cell it owns on the DMDA (see ``pnetsim.grid``).
Arrays are plain contiguous numpy arrays so compiled kernels and TorchScript energies can
work on them in place. Each particle carries a persistent global ``id`` in ``[0, n_total)``,
assigned at sampling and never changed, so runs on different rank counts can be compared
particle by particle and output rows are written at their id.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from pnetsim.constitutive.model import STATE_FIELDS


@dataclass
class ParticleSet:
    """Particle state on this rank. Shapes use ``N`` = local count, ``d`` = dimension.

    Attributes:
        id: ``(N,)`` int64 global id.
        material: ``(N,)`` int32 index into the scene's material list.
        mass: ``(N,)`` m_q.
        vol0: ``(N,)`` initial volume V⁰_q.
        x: ``(N, d)`` position.
        v: ``(N, d)`` velocity.
        C: ``(N, d, d)`` APIC affine matrix.
        F: ``(N, d, d)`` elastic deformation gradient F^E.
        tau: ``(N, d, d)`` Kirchhoff stress τ(F^E), left by the return mapping for the next P2G.
        state: ``(N, len(STATE_FIELDS))`` hardening state (see ``constitutive.model``).
        accel: ``(N, d)`` the last implicit step's acceleration from internal and wall forces,
            Σ_i w_iq (v_i^{n+1} − v*_i) / Δt (gravity excluded): the next implicit step's
            initial guess (``[integrator] initial_guess``). Zero at sampling and in explicit
            runs.
    """

    id: np.ndarray
    material: np.ndarray
    mass: np.ndarray
    vol0: np.ndarray
    x: np.ndarray
    v: np.ndarray
    C: np.ndarray
    F: np.ndarray
    tau: np.ndarray
    state: np.ndarray
    accel: np.ndarray

    @classmethod
    def empty(cls, dim: int, n: int = 0) -> ParticleSet:
        """Uninitialised arrays for ``n`` particles (F = I, C = 0, state = 0)."""
        F = np.zeros((n, dim, dim))
        F[:, range(dim), range(dim)] = 1.0
        return cls(
            id=np.zeros(n, np.int64),
            material=np.zeros(n, np.int32),
            mass=np.zeros(n),
            vol0=np.zeros(n),
            x=np.zeros((n, dim)),
            v=np.zeros((n, dim)),
            C=np.zeros((n, dim, dim)),
            F=F,
            tau=np.zeros((n, dim, dim)),
            state=np.zeros((n, len(STATE_FIELDS))),
            accel=np.zeros((n, dim)),
        )

    @staticmethod
    def field_names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(ParticleSet))

    @property
    def dim(self) -> int:
        return self.x.shape[1]

    def __len__(self) -> int:
        return self.id.shape[0]

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by field name (views, not copies)."""
        return {name: getattr(self, name) for name in self.field_names()}

    def take(self, index: np.ndarray) -> ParticleSet:
        """A new set holding the particles selected by ``index`` (copies)."""
        return ParticleSet(**{k: np.ascontiguousarray(a[index]) for k, a in self.arrays().items()})

    @classmethod
    def concatenate(cls, parts: list[ParticleSet], dim: int) -> ParticleSet:
        if not parts:
            return cls.empty(dim)
        return cls(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in cls.field_names()})
