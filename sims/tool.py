"""The soft tool, described once for every backend (paper Sec. V-A).

A cube of edge `size` (46 mm), linear-elastic material (E, ν, density), whose top face is
held by a rigid gripper that follows the commanded planar path exactly. Every backend maps
this one description into its simulator and adds physics only:

- mesh: `cells`³ hexahedra, each split into 6 tetrahedra (`sims.backends.tetmesh`), in the
  gripper frame: x ∈ [−a/2, a/2], y ∈ [−a/2, a/2] (depth), z ∈ [−a, 0] (the gripped top
  face is z = 0; the free face z = −a meets the block). Node id = (ix·n + iy)·n + iz.
- masses: lumped per node by its share of the cells around it (½ per boundary axis), so
  the distribution is symmetric whatever the tetrahedral split; total density·a³.
- grip: defined physically, in metres, independent of the mesh: the gripper holds the
  centred square of side `grip_width` of the top face (default: the whole face, as the paper
  attaches the cube by its top face). The held nodes are the top-face nodes inside it.
- surface: the outward boundary triangles of the tetrahedra, handed to the camera.
- the gripper-to-world map, the substep rule and the one penetration measure that rejection
  uses (`penetration_depth`) live here too.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from sims.backends.tetmesh import TetMesh, cube_tet_mesh

GRIP_EPS = 1e-9
"""Relative slack (of the tool size) when deciding whether a node lies inside the grip."""


class ToolError(ValueError):
    """A tool description that cannot be built; the message names the field."""


@dataclass(frozen=True)
class Tool:
    """The soft tool: geometry, material, mesh, masses and grip (SI units, gripper frame).

    Fields:
        size: cube edge a, m.
        cells: hexahedral cells per edge of the mesh.
        youngs_modulus: Pa. poissons_ratio: –. density: kg/m³.
        grip_width: side of the centred square of the top face held by the gripper, m.
    Derived (cached): mesh (TetMesh: vertices (n, 3), tets (m, 4), surface (k, 3)),
    node_mass (n,) kg, held (n,) bool, surface_nodes (s,), surface_triangles (k, 3) into
    surface_nodes.
    """

    size: float
    cells: int
    youngs_modulus: float
    poissons_ratio: float
    density: float
    grip_width: float

    def __post_init__(self) -> None:
        if not 0.0 < self.grip_width <= self.size * (1 + GRIP_EPS):
            raise ToolError(
                f"tool.grip_width = {self.grip_width} m must be in (0, tool.size = {self.size}]"
            )
        if self.held.sum() < 4:
            raise ToolError(
                f"tool.grip_width = {self.grip_width} m holds {int(self.held.sum())} node(s) of "
                f"a {self.cells}-cell mesh; at least 4 are needed (widen the grip to ≥ "
                f"{self.size / self.cells:.4g} m or refine tool.cells)"
            )

    @classmethod
    def from_spec(cls, spec, cells: int | None = None) -> Tool:
        """The tool of an `EpisodeSpec` (optionally at another mesh resolution)."""
        return cls(
            size=float(spec.tool_size),
            cells=int(spec.tool_cells if cells is None else cells),
            youngs_modulus=float(spec.tool_youngs_modulus),
            poissons_ratio=float(spec.tool_poissons_ratio),
            density=float(spec.tool_density),
            grip_width=float(spec.tool_grip_width),
        )

    # -- mesh --------------------------------------------------------------------------------
    @cached_property
    def mesh(self) -> TetMesh:
        return cube_tet_mesh(self.size, self.cells)

    @property
    def nodes(self) -> np.ndarray:
        """Rest positions (n, 3), m, gripper frame."""
        return self.mesh.vertices

    @property
    def tets(self) -> np.ndarray:
        return self.mesh.tets

    @cached_property
    def mass(self) -> float:
        """kg: density · size³."""
        return self.density * self.size**3

    @cached_property
    def node_mass(self) -> np.ndarray:
        """(n,) kg lumped by each node's share of the cells around it."""
        n = self.cells + 1
        idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
        share = np.where((idx == 0) | (idx == self.cells), 0.5, 1.0).prod(1)
        return self.density * (self.size / self.cells) ** 3 * share

    @cached_property
    def held(self) -> np.ndarray:
        """(n,) bool: top-face nodes inside the grip square."""
        v = self.nodes
        slack = GRIP_EPS * self.size
        top = np.abs(v[:, 2]) <= slack
        half = self.grip_width / 2 + slack
        return top & (np.abs(v[:, 0]) <= half) & (np.abs(v[:, 1]) <= half)

    @cached_property
    def _surface(self) -> tuple[np.ndarray, np.ndarray]:
        return self.mesh.surface_submesh()

    @property
    def surface_nodes(self) -> np.ndarray:
        """(s,) node ids on the surface."""
        return self._surface[0]

    @property
    def surface_triangles(self) -> np.ndarray:
        """(k, 3) outward triangles into `surface_nodes`."""
        return self._surface[1]

    @property
    def grip_half_width(self) -> float:
        """m: half the side of the held square (what a simulator's grip region spans)."""
        return self.grip_width / 2

    def describe(self) -> dict[str, object]:
        """JSON-ready summary for a dataset's manifest."""
        return {
            "size_m": self.size,
            "cells": self.cells,
            "nodes": len(self.nodes),
            "tetrahedra": len(self.tets),
            "held_nodes": int(self.held.sum()),
            "grip_width_m": self.grip_width,
            "mass_kg": float(self.node_mass.sum()),
            "mass_lumping": "share of the cells around each node",
        }


def tool_from_config(tool_cfg, cells: int | None = None) -> Tool:
    """The tool of a `ToolConfig`."""
    return Tool(
        size=tool_cfg.size,
        cells=int(tool_cfg.cells if cells is None else cells),
        youngs_modulus=tool_cfg.youngs_modulus,
        poissons_ratio=tool_cfg.poissons_ratio,
        density=tool_cfg.density,
        grip_width=tool_cfg.grip_width,
    )


# -- gripper kinematics ------------------------------------------------------------------------
def gripper_to_world(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Gripper-frame points (..., 3) at planar gripper poses (..., 3) (x, z, θ) → world (..., 3).

    θ turns (x, z) counter-clockwise (a rotation about −y); y is unchanged. Pose and points
    broadcast against each other."""
    pose, local = np.asarray(pose, float), np.asarray(local, float)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    x = pose[..., 0] + c * local[..., 0] - s * local[..., 2]
    z = pose[..., 1] + s * local[..., 0] + c * local[..., 2]
    return np.stack(np.broadcast_arrays(x, local[..., 1], z), -1)


def world_to_gripper(pose: np.ndarray, world: np.ndarray) -> np.ndarray:
    """World points (..., 3) → the gripper frame at planar pose (3,) (x, z, θ): the inverse of
    `gripper_to_world`."""
    pose, world = np.asarray(pose, float), np.asarray(world, float)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dz = world[..., 0] - pose[0], world[..., 2] - pose[1]
    return np.stack([c * dx + s * dz, world[..., 1], -s * dx + c * dz], -1)


def gripper_point_velocity(
    pose: np.ndarray, velocity: np.ndarray, world_points: np.ndarray
) -> np.ndarray:
    """World velocity (n, 3), m/s, of points (n, 3) fixed to a gripper at `pose` (3,) moving
    with planar velocity (ẋ, ż, θ̇): v = v_g + θ̇ (−r_z, 0, r_x), r from the gripper origin."""
    r = np.asarray(world_points, float)
    v = np.zeros_like(r)
    v[:, 0] = velocity[0] - velocity[2] * (r[:, 2] - pose[1])
    v[:, 2] = velocity[1] + velocity[2] * (r[:, 0] - pose[0])
    return v


def substeps_per_period(control_period: float, dt: float) -> tuple[int, float]:
    """Substeps per control period and the time step (s) that divides the period exactly.

    Rounds the count up, so the step actually taken never exceeds the configured `dt`."""
    n = max(1, int(np.ceil(control_period / dt - 1e-9)))
    return n, control_period / n


# -- penetration -------------------------------------------------------------------------------
def polygon_depth(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Depth (n,), m, of points (n, 2) inside a convex counter-clockwise polygon (V, 2);
    0 for points outside."""
    d = np.roll(vertices, -1, 0) - vertices
    normals = np.stack([d[:, 1], -d[:, 0]], -1) / np.linalg.norm(d, axis=1, keepdims=True)
    dist = points @ normals.T - np.sum(vertices * normals, axis=1)  # (n, V) signed distances
    return np.maximum(-dist.max(1, initial=-np.inf), 0.0)


def penetration_depth(
    tool_points: np.ndarray, block_vertices: np.ndarray, half_depth: float
) -> float:
    """The one penetration measure rejection uses, m: the deeper of
    - the tool's nodes (n, 3), world, inside the block prism (x–z polygon (V, 2), world,
      extruded over |y| < half_depth), and
    - the block's vertices below the ground (z < 0).
    Backends that keep the state on a device compute the same measure there;
    `penetration_depths` computes it for many substeps at once."""
    p = np.asarray(tool_points, float)
    inside = np.abs(p[:, 1]) < half_depth
    tool = polygon_depth(p[inside][:, [0, 2]], block_vertices).max(initial=0.0)
    ground = max(0.0, -float(np.min(block_vertices[:, 1])))
    return float(max(tool, ground))


def penetration_depths(
    tool_points: np.ndarray, block_poses: np.ndarray, vertices: np.ndarray, half_depth: float
) -> np.ndarray:
    """`penetration_depth` for S states at once, (S,) m: tool nodes (S, n, 3) world, block
    poses (S, 3) (x, z, θ), polygon vertices (V, 2) in the block frame."""
    p = np.asarray(tool_points, float)
    pose = np.asarray(block_poses, float)
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    dx, dz = p[..., 0] - pose[:, None, 0], p[..., 2] - pose[:, None, 1]
    local = np.stack([c * dx + s * dz, -s * dx + c * dz], -1)  # (S, n, 2), block frame
    depth = polygon_depth(local.reshape(-1, 2), vertices).reshape(local.shape[:2])
    depth[np.abs(p[..., 1]) >= half_depth] = 0.0
    vz = pose[:, None, 1] + s * vertices[None, :, 0] + c * vertices[None, :, 1]
    return np.maximum(depth.max(1, initial=0.0), np.maximum(-vz.min(1), 0.0))
