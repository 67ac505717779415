"""Training ranges of a PlasticityNet energy: where F₀ and h are sampled, and the box around F₀.

Default ranges (used when a run gives none, and by ``random_energy``) are read off each material's
elastic region and the loads of the shipped scenes; F₀ is a *trial* state (the elastic state of
the last step plus one step's deformation), so the ranges reach a little past the yield surface:

- Drucker-Prager sand: principal log-stretches in [−0.1, 0.05] (compression under the column's
  weight is ~1e-2; tension is projected to the tip, log-stretch 0), box ±0.1; ``log_jp`` in
  [0, 0.5] if the volume correction is on, ``plastic_strain`` in [0, 2] under friction hardening.
- Cam-Clay snow: [−0.3, 0.1], box ±0.2 (compaction to J ≈ 0.5 in the snowball scene),
  ``log_jp`` in [min(−0.8, 2·initial_log_jp), 0.3] (the 2D scene reaches −0.79 and dilates
  above 0).
- von Mises metal (analytic or learned return map): [−0.05, 0.05], box ±0.1 (elastic strains are
  below the yield strain, ≤ 1e-2); ``plastic_strain`` in [0, 1] with hardening.
- Elastic materials: [−0.2, 0.2], box ±0.1.

``ranges_from_run`` takes them instead from the F and state recorded in a run's
``particles.h5`` (docs/scenes.md "Output"): the 0.1 and 99.9 percentiles over all frames of the
material's particles' principal log-stretches and hardening columns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pnetsim.constitutive.model import STATE_FIELDS, ConstitutiveModel
from pnetsim.constitutive.plasticity import CamClay, DruckerPrager, LearnedVonMises, VonMises
from pnetsim.constitutive.svd import svd
from pnetsim.nn.contract import hardening_inputs


@dataclass
class TrainingRanges:
    """Principal log-stretch range of F₀ (each axis), the box of F around F₀ and h's ranges."""

    log_stretch: tuple[float, float]
    box: float
    hardening: dict[str, tuple[float, float]] = field(default_factory=dict)

    def as_metadata(self) -> dict:
        return {
            "log_stretch_range": list(self.log_stretch),
            "box": self.box,
            "hardening_ranges": {k: list(v) for k, v in self.hardening.items()},
        }


def default_ranges(material: ConstitutiveModel) -> TrainingRanges:
    cols = hardening_inputs(material)
    if isinstance(material, CamClay):
        lo = min(-0.8, 2.0 * material.initial_log_jp)
        return TrainingRanges((-0.3, 0.1), 0.2, {"log_jp": (lo, 0.3)})
    if isinstance(material, DruckerPrager):
        h = {"log_jp": (0.0, 0.5), "plastic_strain": (0.0, 2.0)}
        return TrainingRanges((-0.1, 0.05), 0.1, {c: h[c] for c in cols})
    if isinstance(material, VonMises | LearnedVonMises):
        return TrainingRanges((-0.05, 0.05), 0.1, {c: (0.0, 1.0) for c in cols})
    return TrainingRanges((-0.2, 0.2), 0.1, {})


def principal_log_stretches(F: np.ndarray) -> np.ndarray:
    """log of the singular values of F (N, d), floored at 1e-6 (the compiled SVD: 25× faster
    than numpy's on 2×2 blocks, and run at every F₀ iterate by ``out_of_range``)."""
    if F.shape[0] == 0:
        return np.zeros((0, F.shape[-1]))
    return np.log(np.maximum(np.abs(svd(F)[1]), 1e-6))


def ranges_from_run(
    path: str | Path,
    material: ConstitutiveModel,
    material_index: int,
    box: float,
    quantile: float = 0.001,
    max_rows: int = 2_000_000,
) -> TrainingRanges:
    """Ranges from the F and state values of material ``material_index`` in a ``particles.h5``."""
    import h5py

    logs, states = [], {c: [] for c in hardening_inputs(material)}
    with h5py.File(path, "r") as f:
        frames = sorted(k for k in f if k.startswith("frame_"))
        if not frames:
            raise ValueError(f"{path} holds no frame_* groups")
        step = max(1, int(np.ceil(len(frames) * f[frames[0]]["material"].shape[0] / max_rows)))
        for name in frames:
            g = f[name]
            keep = g["material"][:] == material_index
            rows = np.flatnonzero(keep)[::step]
            if rows.size == 0:
                continue
            logs.append(principal_log_stretches(g["F"][:][rows]).ravel())
            for c in states:
                states[c].append(g[c][:][rows])
    if not logs:
        raise ValueError(f"{path}: no particle of material index {material_index}")
    allv = np.concatenate(logs)
    lo, hi = np.quantile(allv, [quantile, 1.0 - quantile])
    hard = {}
    for c, vals in states.items():
        v = np.concatenate(vals)
        a, b = np.quantile(v, [quantile, 1.0 - quantile])
        hard[c] = (float(a), float(max(b, a + 1e-3)))
    assert all(c in STATE_FIELDS for c in hard)
    return TrainingRanges((float(lo), float(max(hi, lo + 1e-3))), box, hard)
