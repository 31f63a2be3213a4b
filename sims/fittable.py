"""Which of each backend's own options `drc calibrate` may fit, beside those options
(sims.config's `[sim.<backend>]` sections): per backend, a table of parameters (option path,
bounds, log or linear scale, physical meaning) and the set fitted when none is named; and the
option-path helpers the search moves along (`get_option`, `with_values`).

Only a backend's own options are here: the definitions (tool, scene, policy, camera) are
never fitted, so a backend swap still swaps simulators only. No simulator is imported.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sims.config import ConfigError, GenerationConfig, parse_config


@dataclass(frozen=True)
class Parameter:
    """One fitted value: `option` is its dotted config path, with `[k]` for an element of a
    tuple option (e.g. "sim.mujoco.tool_solref[0]"); searched in [low, high], on a log scale
    if `log`; `meaning` says what it is physically."""

    option: str
    low: float
    high: float
    log: bool
    meaning: str
    unset: str | None = None
    """The field whose value applies while the option is None (e.g. tool.poissons_ratio)."""
    dt_floor: float | None = None
    """For a time constant the simulator raises to `dt_floor` × its time step (MuJoCo: a
    contact time constant below 2 dt becomes 2 dt): the value it simulates with and the
    bounds searched start there (`at`)."""
    dt_option: str | None = None
    """The time step `dt_floor` multiplies (e.g. "sim.mujoco.dt")."""

    def floor(self, cfg: GenerationConfig) -> float:
        """The least value `cfg`'s simulator uses (`dt_floor` × its dt; 0 without one)."""
        if self.dt_floor is None or self.dt_option is None:
            return 0.0
        return self.dt_floor * float(get_option(cfg, self.dt_option))

    def current(self, cfg: GenerationConfig) -> float:
        """The value `cfg` simulates with (the `unset` field's while the option is None, at
        least `floor`)."""
        value = get_option(cfg, self.option)
        if value is None and self.unset:
            value = get_option(cfg, self.unset)
        return max(float(value), self.floor(cfg))

    def at(self, cfg: GenerationConfig) -> Parameter:
        """This parameter's bounds at `cfg`'s time step: below `floor` a value means the
        floor, so the range starts there and keeps its ratio (log) or width (linear)."""
        low = self.floor(cfg)
        if low <= self.low:
            return self
        high = max(
            self.high, low * self.high / self.low if self.log else low + self.high - self.low
        )
        return dataclasses.replace(self, low=low, high=high)

    def to_unit(self, value: float) -> float:
        """The value's place in [0, 1] between the bounds (clipped)."""
        if self.log:
            u = (math.log(value) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        else:
            u = (value - self.low) / (self.high - self.low)
        return float(min(1.0, max(0.0, u)))

    def from_unit(self, u: float) -> float:
        """The value at place `u` of [0, 1] between the bounds (clipped)."""
        u = float(min(1.0, max(0.0, u)))
        if self.log:
            return float(
                math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
            )
        return float(self.low + u * (self.high - self.low))


def _mujoco_timeconst(option: str, meaning: str) -> Parameter:
    return Parameter(option, 0.002, 0.02, True, meaning, dt_floor=2.0, dt_option="sim.mujoco.dt")


MUJOCO_PARAMETERS: dict[str, Parameter] = {
    "youngs_scale": Parameter(
        "sim.mujoco.youngs_scale",
        0.6,
        1.6,
        True,
        "multiplier on the tool's E in MuJoCo only: the flex's effective stiffness (its "
        "Saint Venant–Kirchhoff law softens in compression; the trilinear flex, 8 control "
        "nodes, is stiffer than the 162-tet mesh)",
    ),
    "poissons_ratio": Parameter(
        "sim.mujoco.poissons_ratio",
        0.0,
        0.45,
        False,
        "the flex's Poisson ratio: how much the pressed tool bulges sideways",
        unset="tool.poissons_ratio",
    ),
    "damping": Parameter(
        "sim.mujoco.damping",
        1e-3,
        0.1,
        True,
        "flex elasticity damping, s: the tool's viscous relaxation time",
    ),
    "tool_timeconst": _mujoco_timeconst(
        "sim.mujoco.tool_solref[0]",
        "tool–block contact time constant, s (≥ 2 dt): how far the tool sinks into the "
        "block under load (stiffness ∝ 1 / timeconst²)",
    ),
    "tool_dampratio": Parameter(
        "sim.mujoco.tool_solref[1]",
        0.3,
        2.0,
        False,
        "tool–block contact damping ratio (1: critically damped)",
    ),
    "ground_timeconst": _mujoco_timeconst(
        "sim.mujoco.ground_solref[0]",
        "block–ground contact time constant, s (≥ 2 dt): how the block sinks and rocks on the "
        "table",
    ),
    "impratio": Parameter(
        "sim.mujoco.impratio",
        1.0,
        100.0,
        True,
        "friction-to-normal impedance ratio: how stiff MuJoCo's soft friction is (how much "
        "a loaded contact creeps before it slides)",
    ),
}
"""`[sim.mujoco]` (sims.config.MujocoOptions) options `drc calibrate` may fit, by name."""

WARP_PARAMETERS: dict[str, Parameter] = {
    "youngs_scale": Parameter(
        "sim.warp.youngs_scale",
        0.6,
        1.6,
        True,
        "multiplier on the tool's E in Newton only: the stable neo-Hookean tool's "
        "effective stiffness",
    ),
    "poissons_ratio": Parameter(
        "sim.warp.poissons_ratio",
        0.0,
        0.45,
        False,
        "the tool's Poisson ratio in Newton: how much the pressed tool bulges sideways",
        unset="tool.poissons_ratio",
    ),
    "stiffness_damping": Parameter(
        "sim.warp.stiffness_damping",
        1e-3,
        0.1,
        True,
        "tool viscosity as a time, s (damping = this · Lamé μ)",
    ),
    "tool_contact_stiffness": Parameter(
        "sim.warp.tool_contact_stiffness",
        1e3,
        1e5,
        True,
        "tool particle–block contact stiffness ke, N/m per particle: how far the tool "
        "sinks into the block",
    ),
    "tool_contact_damping": Parameter(
        "sim.warp.tool_contact_damping",
        0.0,
        2.0,
        False,
        "tool particle–block contact damping kd, N·s/m per particle: how much a tool "
        "particle's approach to the block is resisted (Newton's default: none)",
    ),
    "contact_stiffness": Parameter(
        "sim.warp.contact_stiffness",
        1e4,
        1e6,
        True,
        "block–ground contact stiffness ke, N/m: how the block sinks and rocks on the table",
    ),
    "friction_epsilon": Parameter(
        "sim.warp.friction_epsilon",
        5e-4,
        5e-2,
        True,
        "slip speed, m/s, below which VBD smooths Coulomb friction: how much a loaded "
        "contact creeps before it slides",
    ),
    "contact_damping": Parameter(
        "sim.warp.contact_damping",
        0.0,
        100.0,
        False,
        "block–ground contact damping kd, N·s/m: how fast the block's rocking on the table "
        "dies out (Drake dissipates there by Hunt–Crossley, sim.drake.dissipation)",
    ),
}
"""`[sim.warp]` (sims.config.WarpOptions) options `drc calibrate` may fit, by name."""

FITTABLE: dict[str, dict[str, Parameter]] = {"mujoco": MUJOCO_PARAMETERS, "warp": WARP_PARAMETERS}
"""Per backend: parameter name (what `calibrate.params` takes) → what is fitted. Every option
path is in that backend's own options section."""

DEFAULT_FIT: dict[str, tuple[str, ...]] = {
    "mujoco": ("youngs_scale", "poissons_ratio", "damping", "tool_timeconst", "impratio"),
    "warp": ("youngs_scale", "tool_contact_stiffness", "contact_stiffness", "friction_epsilon"),
}
"""The parameters fitted when `calibrate.params` is not given."""


def _split(option: str) -> tuple[str, int | None]:
    if option.endswith("]"):
        path, index = option[:-1].split("[")
        return path, int(index)
    return option, None


def get_option(cfg: GenerationConfig, option: str) -> Any:
    """The value at a dotted option path (`[k]`: element k of a tuple option)."""
    path, index = _split(option)
    node: Any = cfg
    for part in path.split("."):
        node = getattr(node, part)
    return node if index is None else node[index]


def with_values(cfg: GenerationConfig, values: dict[str, Any]) -> GenerationConfig:
    """`cfg` with options set (option path → value), validated like a config file; a value
    outside the option's allowed range raises ConfigError naming the field."""
    dump = cfg.model_dump(mode="json")
    data = {k: v for k, v in dump.items() if k in GenerationConfig.model_fields}
    for option, value in values.items():
        path, index = _split(option)
        *parents, leaf = path.split(".")
        node = data
        for part in parents:
            node = node[part]
        if index is None:
            node[leaf] = value
        else:
            items = list(node[leaf])
            items[index] = value
            node[leaf] = items
    return parse_config(GenerationConfig, data)


def resolve_params(
    backend: str, names: Sequence[str] | None, cfg: GenerationConfig | None = None
) -> dict[str, Parameter]:
    """The parameters to fit (name → Parameter, bounds `at` `cfg` when given): `names`, or
    DEFAULT_FIT[backend]. Unknown backends and parameter names raise ConfigError naming what
    is known."""
    if backend not in FITTABLE:
        raise ConfigError(
            f"calibrate.backend {backend!r} cannot be calibrated; calibrated backends: "
            f"{', '.join(FITTABLE)}"
        )
    table = FITTABLE[backend]
    names = list(names) if names else list(DEFAULT_FIT[backend])
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(
            f"calibrate.params: unknown {backend} parameter(s) {', '.join(unknown)}; known: "
            f"{', '.join(table)}"
        )
    if len(set(names)) != len(names):
        raise ConfigError(f"calibrate.params names a parameter twice: {', '.join(names)}")
    return {n: table[n] if cfg is None else table[n].at(cfg) for n in names}


def check_bounds(cfg: GenerationConfig, params: dict[str, Parameter]) -> None:
    """Refuse a parameter whose bounds the option does not allow (ConfigError with both)."""
    for name, p in params.items():
        if not p.low < p.high or (p.log and p.low <= 0):
            raise ConfigError(f"parameter {name}: bounds [{p.low}, {p.high}] are not a range")
        for bound in (p.low, p.high):
            try:
                with_values(cfg, {p.option: bound})
            except ConfigError as err:
                raise ConfigError(
                    f"parameter {name}: bound {bound} of [{p.low}, {p.high}] is outside "
                    f"`{p.option}`'s allowed range: {err}"
                ) from None


def fitted_config(
    cfg: GenerationConfig, params: dict[str, Parameter], unit: Sequence[float]
) -> tuple[GenerationConfig, dict[str, float]]:
    """The config at a point of the unit cube, and the values (name → value) it sets."""
    values = {n: p.from_unit(u) for (n, p), u in zip(params.items(), unit, strict=True)}
    return with_values(cfg, {params[n].option: v for n, v in values.items()}), values
