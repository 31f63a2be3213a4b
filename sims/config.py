"""Configuration of data generation: scene, tool, policies, camera, simulator and run.

Every field has a default from the paper (Table I, Sec. V-A) or from trial runs recorded in
the project docs; a TOML file only names what it changes. Unknown or misspelled fields and
out-of-range values are refused with the field's dotted name and the allowed range.
"""

from __future__ import annotations

import difflib
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

M = TypeVar("M", bound=BaseModel)

SHAPES = ("rectangle", "triangle", "pentagon")
PRIMITIVES = ("push", "pivot")


class ConfigError(ValueError):
    """A configuration file or override that cannot be used; the message names the field."""


MAX_TOML_DEPTH = 16
"""Deepest nesting of tables and arrays accepted in a TOML config or --set value (drc's own
fields nest at most 4 deep)."""


def _admits_bool(annotation: Any) -> bool:
    """Whether a field of this type takes true/false (bool, Any, a Literal of them, or a
    union holding one)."""
    if annotation is bool or annotation is Any or annotation is object:
        return True
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return any(isinstance(a, bool) for a in typing.get_args(annotation))
    if origin is typing.Union or origin is types.UnionType:
        return any(_admits_bool(a) for a in typing.get_args(annotation))
    if origin is Annotated:
        return _admits_bool(typing.get_args(annotation)[0])
    return False


def _item_types(annotation: Any, n: int) -> list[Any]:
    """The element types of a tuple/list annotation for a value of n items ([] if none)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Union or origin is types.UnionType:
        for a in args:
            if typing.get_origin(a) in (tuple, list):
                return _item_types(a, n)
        return []
    if origin is tuple:
        return [args[0]] * n if len(args) == 2 and args[1] is Ellipsis else list(args)
    if origin is list:
        return [args[0]] * n if args else []
    return []


class Section(BaseModel):
    """A config section: unknown fields, non-finite numbers and true/false where a number or
    a name is expected (`episodes = true` is not 1) are refused, naming the field."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is None:
            return value
        if isinstance(value, bool) and not _admits_bool(field.annotation):
            raise ValueError(
                f"{str(value).lower()} is a boolean; this field takes a number or a name"
            )
        if isinstance(value, list | tuple):
            for item, kind in zip(value, _item_types(field.annotation, len(value)), strict=False):
                if isinstance(item, bool) and not _admits_bool(kind):
                    raise ValueError(f"{value!r} holds a boolean where a number is expected")
        return value


def _nonblank(value: str) -> str:
    if not value.strip():
        raise ValueError("an output directory must be named (an empty path would mean here)")
    return value


OutDir = Annotated[str, AfterValidator(_nonblank)]
"""An output directory field: a path that is not empty or blank."""


Range = tuple[float, float]


def _check_range(name: str, value: Range, lo: float, hi: float) -> Range:
    a, b = value
    if not (lo <= a <= b <= hi):
        raise ValueError(
            f"{name} must be [low, high] with {lo} <= low <= high <= {hi}, got {value}"
        )
    return value


class ToolConfig(Section):
    """The soft tool: a cube whose top face is fixed to the gripper (paper Sec. V-A)."""

    size: float = Field(0.046, gt=0.01, le=0.2, description="cube edge, m")
    youngs_modulus: float = Field(1.1e4, gt=1e2, le=1e8, description="Pa")
    poissons_ratio: float = Field(0.1, ge=0.0, lt=0.5)
    density: float = Field(30.0, gt=1.0, le=5000.0, description="kg/m^3")
    friction: float = Field(0.8, ge=0.0, le=2.0, description="tool-block Coulomb friction")
    cells: int = Field(3, ge=1, le=8, description="hexahedral cells per cube edge")
    grip_width: float = Field(
        0.046,
        gt=0.0,
        le=0.2,
        description="m, side of the centred square of the top face the gripper holds (the "
        "top-face nodes inside it are held); the default holds the whole face, as the paper "
        "attaches the cube by its top face",
    )


class SceneConfig(Section):
    """Block sampling ranges (paper Table I)."""

    shapes: tuple[Literal["rectangle", "triangle", "pentagon"], ...] = SHAPES
    primitives: tuple[Literal["push", "pivot"], ...] = PRIMITIVES
    width: Range = (0.05, 0.1)
    height: Range = (0.08, 0.15)
    pentagon_side: Range = (0.05, 0.1)
    depth: float = Field(0.09, gt=0.01, le=0.5, description="extrusion along y, m")
    mass: Range = (0.3, 0.43)
    friction_low: float = Field(0.2, ge=0.0, le=2.0)
    friction_span: float = Field(0.6, ge=0.0, le=2.0)
    friction_beta: tuple[float, float] = (2.0, 5.0)
    com_offset: float = Field(
        0.1, ge=0.0, le=0.3, description="max CoM offset from the centroid, fraction of size"
    )
    gravity: float = Field(9.81, ge=0.0, le=30.0)

    @model_validator(mode="after")
    def _ranges(self) -> SceneConfig:
        _check_range("scene.width", self.width, 0.01, 0.5)
        _check_range("scene.height", self.height, 0.01, 0.5)
        _check_range("scene.pentagon_side", self.pentagon_side, 0.01, 0.5)
        _check_range("scene.mass", self.mass, 1e-3, 50.0)
        if not self.shapes or not self.primitives:
            raise ValueError("scene.shapes and scene.primitives must not be empty")
        return self


class PolicyConfig(Section):
    """Scripted push and pivot (paper Sec. V-A); lengths in m, angles in rad."""

    max_steps: int = Field(40, ge=2, le=1000)
    control_period: float = Field(0.05, gt=1e-3, le=1.0, description="s per control step")
    settle_time: float = Field(0.2, ge=0.0, le=5.0, description="s before the first step")
    start_gap: float = Field(0.001, ge=0.0, le=0.02, description="tool-block gap at t=0")
    clearance: float = Field(0.003, ge=0.0, le=0.05, description="min tool height over table")
    push_step: Range = (0.001, 0.002)
    press_steps: int = Field(4, ge=0, le=40)
    press_depth: Range = (0.003, 0.006)
    pivot_arc: Range = (0.25, 0.45)
    noise_translation: float = Field(2e-4, ge=0.0, le=0.01, description="std per step, m")
    noise_rotation: float = Field(0.003, ge=0.0, le=0.2, description="std per step, rad")
    contact_lost_steps: int = Field(
        2, ge=1, le=40, description="consecutive steps without tool contact that end an episode"
    )

    @model_validator(mode="after")
    def _ranges(self) -> PolicyConfig:
        _check_range("policy.push_step", self.push_step, 0.0, 0.02)
        _check_range("policy.press_depth", self.press_depth, 0.0, 0.03)
        _check_range("policy.pivot_arc", self.pivot_arc, 0.0, 1.5)
        return self


class CameraConfig(Section):
    """The one camera: a pinhole that ray-casts the deformed tool surface (world frame)."""

    position: tuple[float, float, float] = (-0.15, -0.30, 0.25)
    target: tuple[float, float, float] = (-0.04, 0.0, 0.07)
    fov_deg: float = Field(40.0, gt=1.0, lt=170.0)
    width: int = Field(96, ge=4, le=1024, description="rays per image row")
    height: int = Field(72, ge=4, le=1024)
    points: int = Field(256, ge=8, le=8192, description="fixed cloud size N")
    noise_std: float = Field(5e-4, ge=0.0, le=0.01, description="Gaussian noise, m")


class MujocoOptions(Section):
    """MuJoCo flex backend (sims.backends.mujoco_flex); defaults from trial runs (docs/backends).
    solref/solimp are MuJoCo's contact softness: (time constant s, damping ratio) and
    (dmin, dmax, width m, midpoint, power); the flex's apply to tool–block contacts."""

    engine: Literal["auto", "c", "warp"] = Field(
        "auto",
        description="'c': MuJoCo C, one model per episode, worlds on threads of one process; "
        "'warp': MuJoCo Warp, the worlds of a batch in one model on Warp's device (sim.device; "
        "'cpu' is Warp's CPU device, for tests); 'auto': 'warp' on cuda, else 'c'. 'c' on "
        "cuda is refused (MuJoCo C has no GPU). docs/backends.md compares the two",
    )
    worlds: int = Field(
        1,
        ge=1,
        le=65536,
        description="episodes advanced together: threads of one process (engine 'c', ≤ 256) "
        "or worlds of one MuJoCo Warp model (engine 'warp')",
    )
    tool_dof: Literal["full", "quadratic", "trilinear"] = Field(
        "trilinear",
        description="the tool's flex: 'full' (every mesh node moves), 'quadratic' (27 control "
        "nodes) or 'trilinear' (8); interpolated flexes keep the full surface for contact. "
        "The default is chosen in docs/backends.md (bench/mujoco_modes.py, generation.py)",
    )
    dt: float = Field(
        0.001,
        gt=1e-5,
        le=0.01,
        description="s; shortened to divide the period. 1 ms lets the contact time constant "
        "be 2 ms (MuJoCo raises one below 2 dt to 2 dt): the full flex is converged there "
        "(bench/press.py); at 2 ms / 4 ms its press force moved 5 % from 3 to 6 cells",
    )
    solver: Literal["Newton", "CG"] = "Newton"
    iterations: int = Field(100, ge=1, le=10000)
    armature: float = Field(
        1e4,
        ge=0.0,
        description="kg (kg·m² for θ) on the gripper body's joints (keeps it on "
        "its commanded path)",
    )
    damping: float = Field(0.01, ge=0.0, le=1.0, description="flex elasticity damping, s")
    youngs_scale: float = Field(
        1.0,
        ge=0.25,
        le=4.0,
        description="dimensionless multiplier on tool.youngs_modulus in this backend only: the "
        "tool's effective stiffness as MuJoCo's flex sees it (its Saint Venant–Kirchhoff law "
        "softens in compression, the trilinear flex stiffens it; `drc calibrate` fits it). "
        "1 uses the tool's E as it is",
    )
    poissons_ratio: float | None = Field(
        None,
        ge=0.0,
        le=0.49,
        description="the flex's Poisson ratio in this backend only (`drc calibrate` may fit "
        "it); None uses tool.poissons_ratio",
    )
    impratio: float = Field(
        10.0,
        ge=1.0,
        le=1e4,
        description="friction-to-normal impedance ratio (elliptic cones); > 1 stiffens MuJoCo's "
        "soft friction, which lets light (~50 mg) flex nodes creep under a tangential load: at 1 "
        "the tool slid up a pentagon's sloped face instead of pushing it; at 100 the contact "
        "vibrated in a static hold (force swing 7 %, residual 0.03 N; 10: 0.6 %, 2e-3 N)",
    )
    tool_solref: tuple[float, float] = Field(
        (0.002, 1.0),
        description="contact time constant (s, ≥ 2 dt: MuJoCo raises a shorter one to 2 dt) "
        "and damping ratio of tool–block contacts",
    )
    tool_solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 0.001, 0.5, 2.0)
    ground_solref: tuple[float, float] = Field((0.002, 1.0), description="block–ground")
    ground_solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 0.001, 0.5, 2.0)
    warp_contacts: int = Field(
        160,
        ge=8,
        le=10_000,
        description="MuJoCo Warp contact buffer per world (the tool's flex gives ≤ 50 contacts "
        "per geom pair, the block–ground pair ≤ 8); an overflow rejects the world",
    )
    warp_constraints: int = Field(
        512,
        ge=8,
        le=100_000,
        description="MuJoCo Warp constraint rows per world (3 per elliptic contact); an "
        "overflow rejects the world",
    )
    warp_tolerance: float = Field(
        0.0,
        ge=0.0,
        le=1e-2,
        description="MuJoCo Warp's solver and line-search tolerance. MuJoCo Warp raises "
        "MuJoCo's 1e-8 to 1e-6 for float32, where CG stopped after 1 iteration with the block's "
        "contact forces 0.02–0.8 N off its dynamics; 0 iterates until the float32 line search "
        "stalls (≈ 15 iterations, 5e-6 N) or sim.mujoco.iterations",
    )
    warp_graph_capture: bool = Field(
        True, description="replay each substep as a captured Warp graph (engine 'warp')"
    )


class DrakeOptions(Section):
    """Drake FEM backend (sims.backends.drake_fem); defaults from trial runs (docs/backends)."""

    dt: float = Field(0.002, gt=1e-5, le=0.01, description="s; 1 ms gives the same labels")
    contact_approximation: Literal["lagged", "sap", "similar"] = "sap"
    stiffness_damping: float = Field(0.01, ge=0.0, le=1.0)
    tool_cells: int | None = Field(
        None,
        ge=1,
        le=8,
        description="hex cells per tool edge for the FEM mesh (6 tets each); None uses tool.cells",
    )
    corner_radius: float = Field(2e-4, gt=0.0, le=0.01, description="m, block corner spheres")
    ground_stiffness: float = Field(1e5, gt=0.0, description="N/m per corner sphere–ground")
    dissipation: float = Field(10.0, ge=0.0, description="Hunt–Crossley dissipation, s/m")
    resolution_hint: float = Field(0.01, gt=0.0, le=0.1, description="m, block hydroelastic mesh")
    ground_size: tuple[float, float, float] = (0.6, 0.3, 0.05)
    ground_resolution_hint: float = Field(0.02, gt=0.0, le=1.0, description="m")
    gripper_kp: float = Field(1e6, gt=0.0, description="N/m gripper PD (θ: 1e-2 of it, N·m/rad)")


class WarpOptions(Section):
    """Newton VBD backend (sims.backends.warp_fem); defaults from trial runs (docs/backends)."""

    dt: float = Field(0.002, gt=1e-5, le=0.01)
    iterations: int | None = Field(
        None,
        ge=1,
        le=2000,
        description="VBD iterations per substep; None: chosen for the tool's mesh "
        "(sims.backends.warp_fem.vbd_iterations: 80 at 3 cells, 360 at 6), where the hanging "
        "tool rests within 0.1 mm / 0.1° upright and tilted 36° (6 cells tilted: 0.096 mm), "
        "and the hold residual is ≤ 1.1e-3 N (bench/press.py; at a fixed 30 "
        "the 6-cell tool rests 0.24 mm off upright, 0.98 mm tilted)",
    )
    worlds: int = Field(16, ge=1, le=65536, description="episodes advanced together")
    contact_stiffness: float = Field(1e5, gt=0.0, le=1e9, description="block–ground ke, N/m")
    contact_damping: float = Field(0.0, ge=0.0, le=1e5, description="block–ground kd, N·s/m")
    tool_contact_stiffness: float = Field(
        1e4, gt=0.0, le=1e9, description="tool particle–block ke, N/m"
    )
    tool_contact_damping: float = Field(0.0, ge=0.0, le=1e5, description="N·s/m")
    contact_gap: float = Field(0.005, ge=0.0, le=0.1, description="rigid detection gap, m")
    soft_contact_gap: float = Field(
        0.004, ge=0.0, le=0.1, description="particle–shape detection gap beyond the radius, m"
    )
    particle_radius: float = Field(
        0.0, ge=0.0, le=0.01, description="tool contact radius, m (0: the mesh surface touches)"
    )
    stiffness_damping: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="tool damping time β, s: Kelvin–Voigt viscous stress β·E·ε̇ as Drake's "
        "stiffness damping and MuJoCo's flex damping (VBD's coefficient β·E/4)",
    )
    youngs_scale: float = Field(
        1.0,
        ge=0.25,
        le=4.0,
        description="dimensionless multiplier on tool.youngs_modulus in this backend only: the "
        "tool's effective stiffness as VBD's stable neo-Hookean sees it (`drc calibrate` fits "
        "it); 1 uses the tool's E as it is",
    )
    poissons_ratio: float | None = Field(
        None,
        ge=0.0,
        le=0.49,
        description="the tool's Poisson ratio in this backend only (`drc calibrate` may fit "
        "it); None uses tool.poissons_ratio",
    )
    friction_epsilon: float = Field(
        1e-2,
        gt=0.0,
        le=1.0,
        description="m/s: below this slip speed VBD's Coulomb friction is smoothed (ramps to μN)",
    )
    graph_capture: bool = True
    max_tool_stretch: float = Field(
        0.05, gt=0.0, le=1.0, description="m a tool particle may stray from its rigid position"
    )


@dataclass(frozen=True)
class BackendEntry:
    """A registered backend: `target` "module:Class" (imported when first asked for, so
    importing `sims` imports no simulator), `options` its `[sim.<name>]` section, `extra` the
    pip extra that installs its simulator."""

    target: str
    options: type[Section]
    extra: str
    engines: tuple[tuple[str, str, str], ...] = ()
    """Other engines of this backend: (engine, "module:Class", pip extra); `backend_engine`
    says which one a config runs."""


BACKENDS: dict[str, BackendEntry] = {
    "mujoco": BackendEntry(
        "sims.backends.mujoco_flex:MujocoBackend",
        MujocoOptions,
        "mujoco",
        engines=(("warp", "sims.backends.mujoco_warp:MujocoWarpBackend", "mujoco-gpu"),),
    ),
    "drake": BackendEntry("sims.backends.drake_fem:DrakeFemBackend", DrakeOptions, "drake"),
    "warp": BackendEntry("sims.backends.warp_fem:WarpFemBackend", WarpOptions, "warp"),
}
"""The one registry of backends, by the name `sim.backend` takes."""
KNOWN_BACKENDS = tuple(BACKENDS)
MUJOCO_WARP_TOOL_DOF = "trilinear"
"""The one `sim.mujoco.tool_dof` MuJoCo Warp runs ('quadratic' is refused by MuJoCo Warp
4.0.0; the full flex is not supported by this backend's batching)."""


class SimConfig(Section):
    backend: str = "mujoco"
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$")
    max_penetration: float = Field(0.005, gt=0.0, le=0.05, description="m; deeper is rejected")
    max_force: float = Field(
        25.0,
        gt=0.0,
        le=1e4,
        description="N; a tool or ground force above this is a blow-up (blocks weigh ≤ 4.2 N)",
    )
    max_speed: float = Field(
        2.0, gt=0.0, le=100.0, description="m/s block speed; faster is rejected"
    )
    mujoco: MujocoOptions = MujocoOptions()
    drake: DrakeOptions = DrakeOptions()
    warp: WarpOptions = WarpOptions()

    @model_validator(mode="after")
    def _known_backend(self) -> SimConfig:
        if self.backend not in KNOWN_BACKENDS:
            raise ValueError(
                f"sim.backend {self.backend!r} is not known; known: {', '.join(KNOWN_BACKENDS)}"
            )
        if self.backend == "mujoco":
            o = self.mujoco
            if o.engine == "c" and self.device != "cpu":
                raise ValueError(
                    f"sim.mujoco.engine = 'c' runs on the CPU only, but sim.device = "
                    f"{self.device!r}: set sim.mujoco.engine = 'warp' (or 'auto') for MuJoCo "
                    "Warp, or sim.device = 'cpu'"
                )
            engine = backend_engine(self)
            if engine == "warp" and o.tool_dof != MUJOCO_WARP_TOOL_DOF:
                raise ValueError(
                    f"sim.mujoco.tool_dof = {o.tool_dof!r} does not run on MuJoCo Warp "
                    f"(sim.mujoco.engine = {o.engine!r}, sim.device = {self.device!r}); the "
                    f"allowed value is {MUJOCO_WARP_TOOL_DOF!r}"
                )
            if engine is None and o.worlds > 256:
                raise ValueError(
                    f"sim.mujoco.worlds = {o.worlds} threads: MuJoCo C takes ≤ 256 "
                    "(sim.mujoco.engine = 'warp' runs more in one model)"
                )
        return self


def backend_engine(sim: SimConfig) -> str | None:
    """The engine of `sim.backend` that this config runs: None for the registered target,
    else a name of `BackendEntry.engines` ('warp' for MuJoCo Warp: sim.mujoco.engine 'warp',
    or 'auto' on cuda)."""
    if sim.backend == "mujoco":
        e = sim.mujoco.engine
        if e == "warp" or (e == "auto" and sim.device != "cpu"):
            return "warp"
    return None


class GenerateConfig(Section):
    episodes: int = Field(300, ge=1, le=10_000_000)
    first_episode: int = Field(
        0,
        ge=0,
        le=10_000_000,
        description="index of the dataset's first episode: it holds episodes first_episode "
        "… first_episode + episodes − 1, each the same as in any dataset of this config "
        "(e.g. a test set disjoint from a training set's 0 … N − 1)",
    )
    workers: int = Field(2, ge=1, le=1024)
    episodes_per_shard: int = Field(16, ge=1, le=100_000)
    out: OutDir = "runs/quickstart/data"
    executor: Literal["local", "ray", "stream"] = Field(
        "local",
        description="local: worker processes (one backend each); ray: Ray tasks; stream: one "
        "process drives batches of the backend's worlds on sim.device with the device camera "
        "while worker processes sample episodes and write shards (device backends: warp)",
    )
    ray_address: str | None = Field(
        None, description="Ray cluster to join (None: start a local one with `workers` CPUs)"
    )
    task_retries: int = Field(3, ge=0, le=100, description="Ray retries of a lost shard task")
    devices: tuple[str, ...] = Field(
        (), description="one worker per device (e.g. cuda:0, cuda:1), overriding sim.device"
    )

    @model_validator(mode="after")
    def _devices(self) -> GenerateConfig:
        import re

        bad = [d for d in self.devices if not re.fullmatch(r"cpu|cuda(:\d+)?", d)]
        if bad:
            raise ValueError(f"generate.devices: {bad} are not cpu or cuda[:k]")
        return self


class GenerationConfig(Section):
    """Everything that decides a dataset's contents (stored in its manifest)."""

    seed: int = Field(0, ge=0, le=2**63 - 1)
    sim: SimConfig = SimConfig()
    tool: ToolConfig = ToolConfig()
    scene: SceneConfig = SceneConfig()
    policy: PolicyConfig = PolicyConfig()
    camera: CameraConfig = CameraConfig()
    generate: GenerateConfig = GenerateConfig()


def _known_fields(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    for key in loc[:-1]:
        field = model.model_fields.get(str(key))
        if field is None or not isinstance(field.annotation, type):
            return []
        if not issubclass(field.annotation, BaseModel):
            return []
        model = field.annotation
    return list(model.model_fields)


def format_validation_error(err: ValidationError, model: type[BaseModel]) -> str:
    """One line per problem: dotted field name, what is wrong, what is allowed."""
    lines = []
    for e in err.errors():
        loc = tuple(e["loc"])
        name = ".".join(str(p) for p in loc) or "<config>"
        if e["type"] == "extra_forbidden":
            known = _known_fields(model, loc)
            hint = difflib.get_close_matches(str(loc[-1]), known, n=1)
            msg = f"unknown config field `{name}`"
            if hint:
                msg += f" (did you mean `{'.'.join(map(str, (*loc[:-1], hint[0])))}`?)"
            if known:
                msg += f"; known here: {', '.join(known)}"
        else:
            ctx = e.get("ctx") or {}
            bound = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in ("gt", "ge", "lt", "le"))
            msg = f"config field `{name}` = {e.get('input')!r}: {e['msg']}"
            if bound:
                msg += f" (allowed: {bound})"
        lines.append(msg)
    return "\n".join(lines)


def set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set `a.b.c = value` in a nested dict, creating tables on the way."""
    *parents, leaf = dotted.split(".")
    node = data
    for p in parents:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"config field `{dotted}`: `{p}` is not a table")
    node[leaf] = value


def parse_config(model: type[M], data: dict[str, Any]) -> M:
    """Validate a nested dict against `model`, raising ConfigError with readable lines."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, model)) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError names the file and what is wrong with it."""
    path = Path(path)
    if path.is_dir():
        tomls = sorted(p.name for p in path.glob("*.toml"))
        hint = f" (it holds {', '.join(tomls[:6])})" if tomls else ""
        raise ConfigError(f"config file {path} is a directory; name a TOML file in it{hint}")
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"config file {path} is not UTF-8 text (byte {err.start}: {err.object[err.start]:#04x})"
            "; TOML files must be UTF-8: re-save it as UTF-8"
        ) from None
    except OSError as err:
        raise ConfigError(f"config file {path} cannot be read ({err.strerror})") from None
    return parse_toml(text, f"config file {path}")


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """TOML text as a dict; ConfigError naming `where` if it is not TOML or nests deeper
    than MAX_TOML_DEPTH."""
    from sims.diskio import json_depth

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{where} is not valid TOML: {err}") from None
    except RecursionError:
        data = None
    if data is None or json_depth(data) > MAX_TOML_DEPTH:
        raise ConfigError(
            f"{where} nests tables or arrays more than {MAX_TOML_DEPTH} deep; no drc config "
            "field nests more than 4"
        )
    return data


def load_generation_config(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> GenerationConfig:
    """Read a TOML file (sections other than generation's are ignored) and apply overrides."""
    data = read_toml(path) if path else {}
    data = {k: v for k, v in data.items() if k in GenerationConfig.model_fields}
    for key, value in (overrides or {}).items():
        set_dotted(data, key, value)
    return parse_config(GenerationConfig, data)
