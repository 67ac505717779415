"""Scene files: a typed, validated configuration built from TOML.

A scene is a TOML file (schema in ``docs/scenes.md``). ``load_scene`` reads it, applies
command-line overrides, and validates everything before any output exists: unknown keys,
wrong types and out-of-range values raise ``SceneError`` naming the dotted key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from pnetsim.constitutive import VonMises, parse_material
from pnetsim.constitutive.model import ConstitutiveModel
from pnetsim.errors import SceneError

FACES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")
WallKind = Literal["sticky", "slip", "separate"]
#: Where an implicit step's Newton iteration starts (``[integrator] initial_guess``).
InitialGuess = Literal["previous", "inertial"]
WALL_KINDS: tuple[str, ...] = ("sticky", "slip", "separate")


class WallKinds(dict):
    """The ``[boundary]`` table: face → kind, with the faces' Coulomb coefficients in
    ``friction`` (face → μ, slip and separate faces only), so that ``Walls(grid, kinds, w)``
    gets both from ``Scene.boundary``."""

    friction: dict[str, float]

    def __init__(self, kinds: dict[str, str], friction: dict[str, float]) -> None:
        super().__init__(kinds)
        self.friction = dict(friction)


_REQUIRED = object()


class _Table:
    """Typed reads from one TOML table; ``done()`` rejects the keys nobody read."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, dict):
            raise SceneError(path, f"expected a table, got {type(data).__name__}")
        self.data, self.path, self.seen = data, path, set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def raw(self, name: str, default: Any = _REQUIRED) -> Any:
        self.seen.add(name)
        if name in self.data:
            return self.data[name]
        if default is _REQUIRED:
            raise SceneError(self.key(name), "required key is missing")
        return default

    def number(self, name: str, default: Any = _REQUIRED, *, positive: bool = False) -> float:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SceneError(self.key(name), f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise SceneError(self.key(name), f"must be finite, got {value!r}")
        if positive and value <= 0:
            raise SceneError(self.key(name), f"must be > 0, got {value!r}")
        return float(value)

    def integer(self, name: str, default: Any = _REQUIRED, *, minimum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(self.key(name), f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise SceneError(self.key(name), f"must be ≥ {minimum}, got {value}")
        return value

    def boolean(self, name: str, default: Any = _REQUIRED) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise SceneError(self.key(name), f"expected true or false, got {value!r}")
        return value

    def string(self, name: str, default: Any = _REQUIRED, choices: tuple[str, ...] = ()) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise SceneError(self.key(name), f"expected a string, got {value!r}")
        if choices and value not in choices:
            raise SceneError(self.key(name), f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def vector(self, name: str, dim: int, default: Any = _REQUIRED) -> tuple[float, ...]:
        value = self.raw(name, default)
        if (
            not isinstance(value, list | tuple)
            or len(value) != dim
            or any(isinstance(c, bool) or not isinstance(c, int | float) for c in value)
        ):
            raise SceneError(self.key(name), f"expected {dim} numbers, got {value!r}")
        if not all(math.isfinite(c) for c in value):
            raise SceneError(self.key(name), f"must be finite, got {value!r}")
        return tuple(float(c) for c in value)

    def table(self, name: str, default: Any = _REQUIRED) -> _Table:
        return _Table(self.raw(name, default), self.key(name))

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            raise SceneError(
                self.key(unknown[0]),
                f"unknown key (expected one of: {', '.join(sorted(self.seen))})",
            )


@dataclass(frozen=True)
class DomainConfig:
    """The box ``[0, size]`` and its grid."""

    size: tuple[float, ...]
    """Box extent per axis, m. Its length sets the dimension (2 or 3)."""
    dx: float
    """Grid spacing Δx, m; ``size / dx`` must be whole numbers of cells."""
    wall_cells: int = 3
    """Thickness, in cells, of the wall layer where boundary conditions act."""

    @property
    def dim(self) -> int:
        return len(self.size)

    @property
    def cells(self) -> tuple[int, ...]:
        return tuple(round(s / self.dx) for s in self.size)


@dataclass(frozen=True)
class BodyConfig:
    """A region filled with particles of one material."""

    shape: Literal["box", "sphere"]
    material: str
    lower: tuple[float, ...] = ()
    """Box: lower corner, m."""
    upper: tuple[float, ...] = ()
    """Box: upper corner, m."""
    center: tuple[float, ...] = ()
    """Sphere: center, m (also the rotation center of a box: its midpoint)."""
    radius: float = 0.0
    """Sphere: radius, m."""
    velocity: tuple[float, ...] = ()
    """Initial translational velocity, m/s."""
    angular_velocity: tuple[float, ...] = ()
    """Initial rigid rotation rate about ``center``, rad/s (1 value in 2D, 3 in 3D)."""

    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        if self.shape == "box":
            return self.lower, self.upper
        return (
            tuple(c - self.radius for c in self.center),
            tuple(c + self.radius for c in self.center),
        )


@dataclass(frozen=True)
class ParticlesConfig:
    per_cell: int = 4
    """Particles per grid cell; must be k^dim (a k-per-axis lattice)."""
    jitter: float = 0.0
    """Random offset of each lattice point, as a fraction of the lattice spacing, in [0, 0.5)."""
    seed: int = 0
    """Seed of the jitter (results do not depend on the rank count)."""

    def per_axis(self, dim: int) -> int:
        return round(self.per_cell ** (1.0 / dim))


@dataclass(frozen=True)
class IntegratorConfig:
    type: Literal["explicit", "implicit"] = "explicit"
    dt: float = 1e-4
    """Time step, s."""
    cfl: float = 0.4
    """CFL number C in Δt ≤ C Δx / c, c = sqrt((λ + 2μ)/ρ)."""
    on_cfl_violation: Literal["error", "substep"] = "error"
    """``error``: refuse a Δt above the limit; ``substep``: split each step into stable substeps."""
    gravity: tuple[float, ...] = ()
    """Gravitational acceleration, m/s²."""
    tolerance: float = 1e-2
    """Implicit: relative velocity tolerance of the Newton solve and of the F₀ fixed-point
    loop. A solve or loop has converged when no nodal change (``criterion``) exceeds
    ``tolerance · U`` in an iteration, U = max(max_i |v_i^n + Δt g|, |g| Δt) (m/s)."""
    criterion: Literal["velocity", "volume"] = "volume"
    """Implicit: what ``tolerance`` bounds: every node's velocity change (``velocity``), or
    that change weighted by the share of the node's cell that material fills,
    max_i φ_i |Δv_i| with φ_i = min(1, Σ_q w_iq V⁰_q / Δx^d) (``volume``, the default: nodes
    at free surfaces and stencil edges count in proportion; runs/validation/README.md)."""
    initial_guess: InitialGuess = "previous"
    """Implicit: where Newton starts. ``inertial``: v*_i = v_i^n + Δt g. ``previous`` (the
    default): v*_i + Δt ā_i, with ā_i the mass-weighted P2G of the acceleration each particle
    took from internal and wall forces in its last implicit step (``ParticleSet.accel``), so a
    steadily loaded or flowing body starts next to its solution. A step that fails from it is
    retried from v* before Δt is cut."""
    max_fixed_point_iterations: int = 50
    """Implicit: cap on F₀ iterations per step; a step that hits it is retried with Δt/2."""
    max_cutbacks: int = 4
    """Implicit: how many times a failed step may be retried with Δt halved (nested)."""
    anderson_depth: int = 5
    """Implicit: iterates kept for Anderson mixing of the F₀ loop (0 = plain fixed point)."""
    nesting: Literal["solve", "newton"] = "newton"
    """Implicit: one F₀ iteration is a full SNES solve (``solve``) or one Newton step."""
    regularize: Literal["plastic", "all"] = "plastic"
    """Implicit: where μ_s acts: on particles whose F₀ yields (``plastic``) or on all."""


@dataclass(frozen=True)
class EnergyConfig:
    """How the implicit solver treats one material (``energy`` and ``mu_s`` keys)."""

    network: Path | None = None
    """TorchScript PlasticityNet file, or None for ``energy = "elastic"`` (NN = ψ)."""
    condensed: bool = False
    """``energy = "condensed"``: von Mises's exact one-step potential, no F₀ loop."""
    mu_s: float | None = None
    """Stability regularizer μ_s, Pa; None means the material's shear modulus."""


@dataclass(frozen=True)
class OutputConfig:
    interval: float = 0.01
    """Simulated time between saved frames, s."""
    grid_mass: bool = False
    """Also save the grid mass field with each frame."""
    checkpoint_every: int = 10
    """Frames between checkpoints (a checkpoint is always written at the end)."""


@dataclass(frozen=True)
class Scene:
    """A validated scene. ``materials`` maps names to constitutive models."""

    title: str
    domain: DomainConfig
    boundary: dict[str, WallKind]
    particles: ParticlesConfig
    materials: dict[str, ConstitutiveModel]
    bodies: tuple[BodyConfig, ...]
    integrator: IntegratorConfig
    end_time: float
    output: OutputConfig
    source: str = field(default="", repr=False)
    """The TOML text the scene came from (stored with the output)."""
    energies: dict[str, EnergyConfig] = field(default_factory=dict)
    """Per material: the implicit solver's energy (``energy``, ``mu_s`` keys)."""
    friction: dict[str, float] = field(default_factory=dict)
    """Coulomb friction coefficient μ per face (``[boundary.friction]``; 0 on sticky faces)."""

    @property
    def dim(self) -> int:
        return self.domain.dim

    @property
    def material_names(self) -> tuple[str, ...]:
        return tuple(self.materials)

    def wave_speed(self) -> float:
        """The fastest P-wave speed c = sqrt((λ + 2μ)/ρ) over the scene's materials."""
        return max(m.wave_speed() for m in self.materials.values())

    def stable_dt(self) -> float:
        """The CFL limit C Δx / c (docs/method.md §2)."""
        return self.integrator.cfl * self.domain.dx / self.wave_speed()


def _domain(t: _Table) -> DomainConfig:
    size = t.raw("size")
    if not isinstance(size, list) or len(size) not in (2, 3):
        raise SceneError(t.key("size"), f"expected 2 or 3 numbers (2D or 3D), got {size!r}")
    size = t.vector("size", len(size))
    if any(s <= 0 for s in size):
        raise SceneError(t.key("size"), f"every extent must be > 0, got {list(size)}")
    dx = t.number("dx", positive=True)
    for axis, s in enumerate(size):
        n = s / dx
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise SceneError(t.key("dx"), f"size[{axis}] = {s} is not a whole number of cells")
    wall = t.integer("wall_cells", 3, minimum=1)
    t.done()
    domain = DomainConfig(size=size, dx=dx, wall_cells=wall)
    if min(domain.cells) < 2 * wall + 3:
        raise SceneError(t.key("dx"), f"{domain.cells} cells leave no interior inside the walls")
    return domain


def _boundary(t: _Table, dim: int) -> WallKinds:
    """Face kinds and, from ``[boundary.friction]``, their Coulomb coefficients.

    ``friction.default`` applies to every slip or separate face not named; a coefficient named
    on a sticky face, a negative one or one on an unknown face is an error naming its key.
    """
    faces = FACES[: 2 * dim]
    default = t.string("default", "slip", WALL_KINDS)
    walls = {face: t.string(face, default, WALL_KINDS) for face in faces}
    ft = t.table("friction", {})
    mu_default = ft.number("default", 0.0)
    if mu_default < 0.0:
        raise SceneError(ft.key("default"), f"must be ≥ 0, got {mu_default}")
    friction = {}
    for face in faces:
        mu = ft.number(face, mu_default)
        if mu < 0.0:
            raise SceneError(ft.key(face), f"must be ≥ 0, got {mu}")
        if walls[face] == "sticky":
            if face in ft.data:
                raise SceneError(
                    ft.key(face),
                    f"{face} is sticky (v = 0): friction needs a slip or separate face",
                )
            mu = 0.0
        friction[face] = mu
    ft.done()
    t.done()
    return WallKinds(walls, friction)


def _body(t: _Table, dim: int, domain: DomainConfig, materials: dict) -> BodyConfig:
    shape = t.string("shape", choices=("box", "sphere"))
    material = t.string("material")
    if material not in materials:
        known = ", ".join(materials) or "none defined"
        raise SceneError(t.key("material"), f"unknown material {material!r} (known: {known})")
    kw: dict[str, Any] = {}
    if shape == "box":
        lower, upper = t.vector("lower", dim), t.vector("upper", dim)
        if any(a >= b for a, b in zip(lower, upper, strict=True)):
            raise SceneError(t.key("upper"), f"must exceed lower {list(lower)}, got {list(upper)}")
        center = tuple(0.5 * (a + b) for a, b in zip(lower, upper, strict=True))
        kw.update(lower=lower, upper=upper, center=center)
    else:
        kw.update(center=t.vector("center", dim), radius=t.number("radius", positive=True))
    velocity = t.vector("velocity", dim, [0.0] * dim)
    n_omega = 1 if dim == 2 else 3
    omega = t.vector("angular_velocity", n_omega, [0.0] * n_omega)
    t.done()
    body = BodyConfig(
        shape=shape, material=material, velocity=velocity, angular_velocity=omega, **kw
    )  # type: ignore[arg-type]
    lo, hi = body.bounds()
    inner_lo = domain.wall_cells * domain.dx
    for axis in range(dim):
        inner_hi = domain.size[axis] - inner_lo
        if lo[axis] < inner_lo - 1e-12 or hi[axis] > inner_hi + 1e-12:
            raise SceneError(
                t.path,
                f"extends over [{lo[axis]:g}, {hi[axis]:g}] on axis {'xyz'[axis]}, outside the "
                f"interior [{inner_lo:g}, {inner_hi:g}] (box minus {domain.wall_cells} wall cells)",
            )
    return body


def _energy(
    name: str, table: dict[str, Any], model: ConstitutiveModel, base_dir: Path | None
) -> EnergyConfig:
    """The ``energy`` and ``mu_s`` keys of ``[materials.NAME]`` (docs/materials.md)."""
    key = f"materials.{name}"
    energy = table.get("energy", "elastic")
    if not isinstance(energy, str) or not energy:
        raise SceneError(
            f"{key}.energy", f'expected "elastic", "condensed" or a model file, got {energy!r}'
        )
    mu_s = table.get("mu_s")
    if not model.is_plastic:
        for k in ("energy", "mu_s"):
            if k in table and (k != "energy" or energy != "elastic"):
                raise SceneError(
                    f"{key}.{k}", "only plastic materials have a relaxed energy; remove it"
                )
        return EnergyConfig()
    if mu_s is not None:
        if isinstance(mu_s, bool) or not isinstance(mu_s, int | float) or not mu_s >= 0:
            raise SceneError(f"{key}.mu_s", f"must be a number ≥ 0 (Pa), got {mu_s!r}")
        mu_s = float(mu_s)
    if energy == "elastic":
        return EnergyConfig(network=None, mu_s=mu_s)
    if energy == "condensed":
        if not isinstance(model, VonMises):
            raise SceneError(
                f"{key}.energy",
                '"condensed" exists for plasticity = "von_mises" on stvk_hencky only (its '
                'radial return is a closest-point projection); use "elastic" or a '
                "PlasticityNet file",
            )
        if mu_s is not None:
            raise SceneError(f"{key}.mu_s", 'energy = "condensed" has no F0 loop; remove mu_s')
        return EnergyConfig(condensed=True)
    path = Path(energy)
    if not path.is_absolute():
        path = (base_dir or Path.cwd()) / path
    return EnergyConfig(network=path, mu_s=mu_s)


def scene_from_dict(data: dict[str, Any], source: str = "", base_dir: Path | None = None) -> Scene:
    """Validate a parsed scene (see ``docs/scenes.md``); model files resolve from ``base_dir``."""
    top = _Table(data, "")
    title = top.string("title", "untitled")
    domain = _domain(top.table("domain"))
    dim = domain.dim
    boundary = _boundary(top.table("boundary", {}), dim)

    pt = top.table("particles", {})
    particles = ParticlesConfig(
        per_cell=pt.integer("per_cell", 4 if dim == 2 else 8, minimum=1),
        jitter=pt.number("jitter", 0.0),
        seed=pt.integer("seed", 0, minimum=0),
    )
    pt.done()
    k = particles.per_axis(dim)
    if k**dim != particles.per_cell:
        raise SceneError(
            "particles.per_cell", f"must be k^{dim} for a lattice, got {particles.per_cell}"
        )
    if not 0.0 <= particles.jitter < 0.5:
        raise SceneError("particles.jitter", f"must be in [0, 0.5), got {particles.jitter}")

    mt = top.table("materials")
    if not mt.data:
        raise SceneError("materials", "define at least one material table [materials.NAME]")
    materials = {name: parse_material(name, mt.raw(name), dim) for name in mt.data}
    energies = {name: _energy(name, mt.raw(name), materials[name], base_dir) for name in materials}

    bodies_raw = top.raw("bodies")
    if not isinstance(bodies_raw, list) or not bodies_raw:
        raise SceneError("bodies", "expected at least one [[bodies]] table")
    bodies = tuple(
        _body(_Table(b, f"bodies[{i}]"), dim, domain, materials) for i, b in enumerate(bodies_raw)
    )

    it = top.table("integrator", {})
    integrator = IntegratorConfig(
        type=it.string("type", "explicit", ("explicit", "implicit")),  # type: ignore[arg-type]
        dt=it.number("dt", positive=True),
        cfl=it.number("cfl", 0.4, positive=True),
        on_cfl_violation=it.string("on_cfl_violation", "error", ("error", "substep")),  # type: ignore[arg-type]
        gravity=it.vector("gravity", dim, [0.0] * (dim - 1) + [-9.81]),
        tolerance=it.number("tolerance", 1e-2, positive=True),
        criterion=it.string("criterion", "volume", ("velocity", "volume")),  # type: ignore[arg-type]
        initial_guess=it.string("initial_guess", "previous", ("previous", "inertial")),  # type: ignore[arg-type]
        max_fixed_point_iterations=it.integer("max_fixed_point_iterations", 50, minimum=1),
        max_cutbacks=it.integer("max_cutbacks", 4, minimum=0),
        anderson_depth=it.integer("anderson_depth", 5, minimum=0),
        regularize=it.string("regularize", "plastic", ("plastic", "all")),  # type: ignore[arg-type]
        nesting=it.string("nesting", "newton", ("solve", "newton")),  # type: ignore[arg-type]
    )
    it.done()
    if integrator.cfl > 1.0:
        raise SceneError("integrator.cfl", f"must be ≤ 1, got {integrator.cfl}")
    if integrator.tolerance >= 1.0:
        raise SceneError("integrator.tolerance", f"must be < 1, got {integrator.tolerance}")

    tt = top.table("time")
    end_time = tt.number("end", positive=True)
    tt.done()

    ot = top.table("output", {})
    output = OutputConfig(
        interval=ot.number("interval", 0.01, positive=True),
        grid_mass=ot.boolean("grid_mass", False),
        checkpoint_every=ot.integer("checkpoint_every", 10, minimum=1),
    )
    ot.done()
    top.done()
    return Scene(
        title=title,
        domain=domain,
        boundary=boundary,
        particles=particles,
        materials=materials,
        bodies=bodies,
        integrator=integrator,
        end_time=end_time,
        output=output,
        source=source,
        energies=energies,
        friction=dict(boundary.friction),
    )


def load_scene(
    path: str | Path,
    *,
    integrator: str | None = None,
    dt: float | None = None,
    end_time: float | None = None,
) -> Scene:
    """Read and validate a scene file; keyword arguments override the file (CLI flags)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(str(path), f"cannot read scene file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(str(path), f"not valid TOML: {exc}") from None
    scene = scene_from_dict(data, source=text, base_dir=path.parent)
    if integrator is not None:
        if integrator not in ("explicit", "implicit"):
            raise SceneError("--integrator", f"must be explicit or implicit, got {integrator!r}")
        scene = replace(scene, integrator=replace(scene.integrator, type=integrator))
    if dt is not None:
        if not dt > 0:
            raise SceneError("--dt", f"must be > 0, got {dt}")
        scene = replace(scene, integrator=replace(scene.integrator, dt=dt))
    if end_time is not None:
        if not end_time > 0:
            raise SceneError("--end-time", f"must be > 0, got {end_time}")
        scene = replace(scene, end_time=end_time)
    return scene
