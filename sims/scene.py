"""The scene: block polygons, the episode specification and its sampler (paper Table I).

Frames: the block frame has its origin at the block's centre of mass (CoM) and its axes
along the world x (table) and z (up) axes when θ = 0; the block is extruded along y over
[-depth/2, depth/2]. Polygon vertices are listed counter-clockwise. The ground is z = 0.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from sims.config import GenerationConfig
from sims.frames import transform_points
from sims.timing import Timing
from sims.tool import Tool

MAX_VERTICES = 5
"""Every polygon has at most this many vertices; arrays over vertices are padded to it."""


def shape_polygon(shape: str, params: dict[str, float]) -> np.ndarray:
    """Polygon (V, 2) in x–z resting on z = 0, counter-clockwise, before centring.

    rectangle: width w, height h. triangle: right triangle with its vertical edge (height h)
    facing the tool (−x side) and base w on the ground. pentagon: regular, side l, on one edge.
    """
    if shape == "rectangle":
        w, h = params["width"], params["height"]
        return np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    if shape == "triangle":
        w, h = params["width"], params["height"]
        return np.array([[0, 0], [w, 0], [0, h]], float)
    if shape == "pentagon":
        side = params["side"]
        # exterior angle 72°: walk the edges counter-clockwise from the bottom edge.
        angles = np.deg2rad(72.0) * np.arange(5)
        steps = side * np.stack([np.cos(angles), np.sin(angles)], -1)
        return np.cumsum(np.vstack([[0, 0], steps[:-1]]), 0)
    raise ValueError(f"unknown shape {shape!r}; known: rectangle, triangle, pentagon")


def polygon_moments(poly: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Area, centroid (2,), and second moments per area about the centroid (Sxx, Szz, Sxz)."""
    x, z = poly[:, 0], poly[:, 1]
    xn, zn = np.roll(x, -1), np.roll(z, -1)
    cr = x * zn - xn * z
    area = cr.sum() / 2
    cx = ((x + xn) * cr).sum() / (6 * area)
    cz = ((z + zn) * cr).sum() / (6 * area)
    sxx = ((x**2 + x * xn + xn**2) * cr).sum() / (12 * area) - cx**2
    szz = ((z**2 + z * zn + zn**2) * cr).sum() / (12 * area) - cz**2
    sxz = ((x * zn + 2 * x * z + 2 * xn * zn + xn * z) * cr).sum() / (24 * area) - cx * cz
    return float(area), np.array([cx, cz]), np.array([sxx, szz, sxz])


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything a backend needs to simulate one scripted episode; identical on every backend.

    Fields (SI units, world frame unless said):
        index: episode number within its dataset.
        seed: the episode's own seed (from the run seed and index).
        primitive: "push" or "pivot".
        shape: "rectangle", "triangle" or "pentagon"; shape_params: its sizes, m.
        vertices: (V, 2) polygon in the block frame (origin at the CoM), counter-clockwise.
        depth: extrusion along y, m. mass: kg. inertia: (3, 3) about the CoM, block axes.
        com_offset: (2,) CoM minus polygon centroid, block frame.
        mu_ground: block–ground friction. mu_tool: tool–block friction. gravity: m/s².
        block_pose0: (3,) initial CoM pose (x, z, θ), resting on the ground.
        ee_pose0: (3,) initial gripper pose: origin at the centre of the tool's top face.
        actions: (max_steps, 3) commanded gripper deltas (dx, dz, dθ) per control step.
        pivot_vertex: index into vertices of the pivot (pivot only), else -1.
        contact_edge: index i of the edge vertices[i] → vertices[i+1] the tool starts on.
        tool: the soft tool as described (`sims.tool.Tool`; a backend simulates
            `tool.simulated(its options)`).
        timing: control period and settle time, s (`sims.timing.Timing`; a backend steps
            `timing.stepping(its dt)`).

    Stored flat (`to_metadata`, the dataset schema): the tool as tool_size (m),
    tool_youngs_modulus (Pa), tool_poissons_ratio, tool_density (kg/m³), tool_cells,
    tool_grip_width (m); the timing as control_period, settle_time (s).
    """

    index: int
    seed: int
    primitive: str
    shape: str
    shape_params: dict[str, float]
    vertices: np.ndarray
    depth: float
    mass: float
    inertia: np.ndarray
    com_offset: np.ndarray
    mu_ground: float
    mu_tool: float
    gravity: float
    block_pose0: np.ndarray
    ee_pose0: np.ndarray
    actions: np.ndarray
    pivot_vertex: int
    contact_edge: int
    tool: Tool
    timing: Timing

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    def vertices_world(self, block_pose: np.ndarray) -> np.ndarray:
        """Polygon vertices (V, 2) in the world for a block pose (3,)."""
        return transform_points(block_pose, self.vertices)

    def to_metadata(self) -> dict[str, Any]:
        """JSON-ready description (arrays as lists) stored with the episode: the fields, the
        tool and the timing flattened into their `tool_*` and timing keys (the schema)."""
        d: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "tool":
                d.update({f"tool_{k}": getattr(v, k) for k in _TOOL_KEYS})
            elif f.name == "timing":
                d.update(control_period=v.control_period, settle_time=v.settle_time)
            else:
                d[f.name] = v.tolist() if isinstance(v, np.ndarray) else copy.deepcopy(v)
        return d

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> EpisodeSpec:
        """The spec an episode's metadata (`to_metadata`) describes; other keys are ignored.
        ValueError names a missing key."""
        missing = [k for k in _METADATA_KEYS if k not in meta]
        if missing:
            raise ValueError(f"episode metadata lacks {', '.join(missing)}: not an episode spec")
        tool = Tool(**{k: meta[f"tool_{k}"] for k in _TOOL_KEYS})
        timing = Timing(float(meta["control_period"]), float(meta["settle_time"]))
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in ("tool", "timing"):
                v = meta[f.name]
                kw[f.name] = np.asarray(v, float) if f.name in _ARRAY_FIELDS else v
        return cls(**kw, tool=tool, timing=timing)


_TOOL_KEYS = ("size", "youngs_modulus", "poissons_ratio", "density", "cells", "grip_width")
"""The `Tool` fields stored as `tool_<field>`, in the stored order."""
_ARRAY_FIELDS = ("vertices", "inertia", "com_offset", "block_pose0", "ee_pose0", "actions")
_METADATA_KEYS = (
    *(f.name for f in fields(EpisodeSpec) if f.name not in ("tool", "timing")),
    *(f"tool_{k}" for k in _TOOL_KEYS),
    "control_period",
    "settle_time",
)


def episode_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """Independent generator per (run seed, episode, stream): 0 scene+policy, 1 sensing."""
    return np.random.default_rng(np.random.SeedSequence([seed, index, stream]))


def sample_block(cfg: GenerationConfig, shape: str, rng: np.random.Generator) -> dict[str, Any]:
    """Shape parameters, block-frame polygon, mass, inertia, CoM offset and μ (Table I)."""
    sc = cfg.scene
    if shape == "pentagon":
        params = {"side": float(rng.uniform(*sc.pentagon_side))}
    else:
        params = {"width": float(rng.uniform(*sc.width)), "height": float(rng.uniform(*sc.height))}
    poly = shape_polygon(shape, params)
    area, centroid, second = polygon_moments(poly)
    size = poly.max(0) - poly.min(0)
    offset = rng.uniform(-1.0, 1.0, 2) * sc.com_offset * size
    com = centroid + offset
    mass = float(rng.uniform(*sc.mass))
    sxx, szz, sxz = second
    d2 = sc.depth**2 / 12
    # Uniform prism about its centroid; the small CoM shift is not folded into the inertia.
    inertia = mass * np.array([[d2 + szz, 0, -sxz], [0, sxx + szz, 0], [-sxz, 0, sxx + d2]])
    mu = sc.friction_low + sc.friction_span * float(rng.beta(*sc.friction_beta))
    return {
        "shape_params": params,
        "vertices": poly - com,
        "com_in_shape": com,
        "com_offset": offset,
        "mass": mass,
        "inertia": inertia,
        "mu_ground": float(mu),
        "area": area,
    }


def episode_kind(cfg: GenerationConfig, index: int) -> tuple[str, str]:
    """(primitive, shape) for an episode: cycled so every prefix of a dataset is balanced."""
    prims, shapes = cfg.scene.primitives, cfg.scene.shapes
    return prims[index % len(prims)], shapes[(index // len(prims)) % len(shapes)]


def sample_episode(cfg: GenerationConfig, index: int) -> EpisodeSpec:
    """The episode `index` of a dataset: deterministic given (cfg.seed, index)."""
    from sims.policies import scripted_actions

    rng = episode_rng(cfg.seed, index)
    primitive, shape = episode_kind(cfg, index)
    block = sample_block(cfg, shape, rng)
    com = block["com_in_shape"]
    # The block's lowest point rests on z = 0; its CoM starts at x = 0.
    block_pose0 = np.array([0.0, com[1], 0.0])
    plan = scripted_actions(cfg, primitive, block["vertices"], block_pose0, rng)
    t = cfg.tool
    return EpisodeSpec(
        index=index,
        seed=int(np.random.SeedSequence([cfg.seed, index]).generate_state(1)[0]),
        primitive=primitive,
        shape=shape,
        shape_params=block["shape_params"],
        vertices=block["vertices"],
        depth=cfg.scene.depth,
        mass=block["mass"],
        inertia=block["inertia"],
        com_offset=block["com_offset"],
        mu_ground=block["mu_ground"],
        mu_tool=t.friction,
        gravity=cfg.scene.gravity,
        block_pose0=block_pose0,
        ee_pose0=plan.ee_pose0,
        actions=plan.actions,
        pivot_vertex=plan.pivot_vertex,
        contact_edge=plan.contact_edge,
        tool=Tool.from_config(t),
        timing=Timing.from_config(cfg.policy),
    )
