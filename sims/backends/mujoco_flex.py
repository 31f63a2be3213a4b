"""MuJoCo backend: the tool is a 3D flex (linear-strain FEM, Saint Venant–Kirchhoff) on a
hexahedral grid split into tetrahedra, the block a convex prism mesh on planar joints, the
ground a plane. One MuJoCo model per episode, built as an MJCF string.

World frame: x along the table, z up, y depth. Model:
- tool: (cells+1)³ grid nodes, each a point-mass body on three world-axis slides (MuJoCo's
  fast path for flex stiffness: 3×3 vertex blocks), 6 tetrahedra per cell, mass lumped by
  each node's share of the cube volume. The inner part of the top face (the whole top face
  with < 3 cells) is the gripper's grip: those nodes carry a large armature and gravity
  compensation and their qpos/qvel are written every substep from the gripper pose, so the
  grip follows the commanded path exactly (linear in (x, z, θ) within a control period).
- block: body on slide x, slide z, hinge (axis 0 −1 0, so its angle is θ CCW in x–z) at its
  CoM with the spec's mass and inertia; a convex prism mesh extruded over y ∈ ±depth/2.
- friction: ground and block geoms carry μ_ground (geom–geom uses the max); the flex has
  contact priority 1, so μ_tool and its stiff solref/solimp apply to tool–block contacts.
  MuJoCo's friction is a soft constraint whose slip under a tangential load grows as the
  contact's mass shrinks: on ~50 mg flex nodes it let the tool creep up a sloped face at
  gripper speed instead of pushing the block. `impratio` (MujocoOptions) stiffens friction
  against the normal direction (elliptic cones) without changing μ.
Forces come from `mj_contactForce` (contact frame → world) and are averaged over each
control period with `sims.labels.PeriodMean`.
"""

from __future__ import annotations

import itertools
import logging

import mujoco  # the simulator: this module is imported only when the backend is asked for
import numpy as np

from sims.backends.base import SimulationFailure, SingleWorldBackend, StepResult
from sims.config import GenerationConfig
from sims.labels import CONTACT_FORCE_EPS, PeriodMean, group_by_vertex, wrench_about
from sims.scene import EpisodeSpec

_LOG = logging.getLogger(__name__)
# MuJoCo's own warning sink prints and appends to MUJOCO_LOG.TXT in the working directory.
mujoco.set_mju_user_warning(lambda msg: _LOG.warning("MuJoCo: %s", msg))

_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
)
_CUBE_TETS = np.array(
    [[0, 1 << a, (1 << a) | (1 << b), 7] for a, b in itertools.permutations(range(3), 2)]
)
"""Kuhn split of a unit cube (corner id bit k = offset along axis k) into 6 tetrahedra
around its main diagonal; the same split in every cell gives a conforming mesh."""


def substeps_per_period(control_period: float, dt: float) -> tuple[int, float]:
    """Substeps per control period and the time step (s) that divides the period exactly."""
    n = max(1, int(np.ceil(control_period / dt - 1e-9)))
    return n, control_period / n


class ToolGrid:
    """The tool's node grid in the gripper frame (origin at the top-face centre, x toward
    the block, z up, the cube below z = 0), node id = ix·n² + iy·n + iz.

    Attributes: ref (n³, 3) positions, m; tets (6·cells³, 4); mass (n³,) kg; pinned (n³,)
    bool; surface_nodes (k,) ids; surface_tris (m, 3) outward triangles into surface_nodes."""

    def __init__(self, size: float, cells: int, density: float):
        n = cells + 1
        self.n, self.cells, self.size = n, cells, size
        h = size / cells
        ix, iy, iz = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
        idx = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], 1)
        self.ref = idx * h - np.array([size / 2, size / 2, size])
        # lumped mass: each node's share of the cells around it (½ per boundary axis)
        share = np.where((idx == 0) | (idx == cells), 0.5, 1.0).prod(1)
        self.mass = density * h**3 * share
        corners = np.array([[(c >> k) & 1 for k in range(3)] for c in range(8)])
        cell = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
        node = cell[:, None, :] + corners[None]  # (cells³, 8, 3)
        ids = node @ np.array([n * n, n, 1])
        self.tets = ids[:, _CUBE_TETS].reshape(-1, 4)
        lo, hi = (1, cells - 1) if cells >= 3 else (0, cells)
        top = idx[:, 2] == cells
        inner = (idx[:, 0] >= lo) & (idx[:, 0] <= hi) & (idx[:, 1] >= lo) & (idx[:, 1] <= hi)
        self.pinned = top & inner
        self.surface_nodes, self.surface_tris = self._surface()

    def _surface(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        grid = np.arange(n**3).reshape(n, n, n)
        tris = []
        for axis in range(3):
            for side in (0, n - 1):
                face = np.take(grid, side, axis=axis)
                q00, q10 = face[:-1, :-1].ravel(), face[1:, :-1].ravel()
                q01, q11 = face[:-1, 1:].ravel(), face[1:, 1:].ravel()
                t = np.concatenate([np.stack([q00, q10, q11], 1), np.stack([q00, q11, q01], 1)])
                outward = np.zeros(3)
                outward[axis] = 1.0 if side else -1.0
                p = self.ref[t]
                flip = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]) @ outward < 0
                t[flip] = t[flip][:, ::-1]
                tris.append(t)
        tri = np.concatenate(tris)
        nodes = np.unique(tri)
        remap = np.full(n**3, -1)
        remap[nodes] = np.arange(len(nodes))
        return nodes, remap[tri]

    def world(self, pose: np.ndarray) -> np.ndarray:
        """Node positions (n³, 3) for a gripper pose (x, z, θ), undeformed."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        p = self.ref
        return np.stack(
            [pose[0] + c * p[:, 0] - s * p[:, 2], p[:, 1], pose[1] + s * p[:, 0] + c * p[:, 2]], 1
        )


def contact_forces(data: mujoco.MjData, ids: np.ndarray) -> np.ndarray:
    """(normal, tangent 1, tangent 2) force (len(ids), 3), N, in each contact's frame: what
    `mj_contactForce` returns for elliptic cones (the contact's first three constraint rows;
    zero for a contact excluded from the solver), gathered for many contacts at once."""
    adr = data.contact.efc_address[ids]
    rows = np.maximum(adr, 0)[:, None] + np.arange(3)
    return np.where((adr >= 0)[:, None], data.efc_force[rows], 0.0)


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(values))


def build_mjcf(spec: EpisodeSpec, cfg: GenerationConfig, dt: float, grid: ToolGrid) -> str:
    """MJCF text of one episode's scene (see the module docstring); tool nodes start
    undeformed at spec.ee_pose0, the block at spec.block_pose0 (hinge qpos = θ0)."""
    o = cfg.sim.mujoco
    half = spec.depth / 2
    prism = np.concatenate([np.insert(spec.vertices, 1, y, axis=1) for y in (-half, half)])
    inertia = np.asarray(spec.inertia, float)
    full = [*np.diag(inertia), inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    x0, z0, _ = spec.block_pose0
    nodes = []
    for i, (p, mass, pin) in enumerate(
        zip(grid.world(spec.ee_pose0), grid.mass, grid.pinned, strict=True)
    ):
        extra = f' armature="{o.armature:.17g}"' if pin else ""
        comp = ' gravcomp="1"' if pin else ""
        nodes.append(
            f'    <body name="n{i}" pos="{_fmt(p)}"{comp}>'
            f'<inertial pos="0 0 0" mass="{mass:.17g}" diaginertia="1e-9 1e-9 1e-9"/>'
            f'<joint type="slide" axis="1 0 0"{extra}/><joint type="slide" axis="0 1 0"{extra}/>'
            f'<joint type="slide" axis="0 0 1"{extra}/></body>'
        )
    mu_g = f"{spec.mu_ground:.17g} 0.005 0.0001"
    ground_sol = f'solref="{_fmt(o.ground_solref)}" solimp="{_fmt(o.ground_solimp)}"'
    return f"""<mujoco model="drc_mujoco_flex">
  <compiler autolimits="true"/>
  <option timestep="{dt:.17g}" integrator="discrete" solver="{o.solver}" cone="elliptic"
          impratio="{o.impratio:.17g}" iterations="{o.iterations}"
          gravity="0 0 {-spec.gravity:.17g}"/>
  <asset>
    <mesh name="block" vertex="{_fmt(prism)}"/>
  </asset>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1" friction="{mu_g}" {ground_sol}/>
    <body name="block" pos="{x0:.17g} 0 {z0:.17g}">
      <inertial pos="0 0 0" mass="{spec.mass:.17g}" fullinertia="{_fmt(full)}"/>
      <joint name="block_x" type="slide" axis="1 0 0"/>
      <joint name="block_z" type="slide" axis="0 0 1"/>
      <joint name="block_theta" type="hinge" axis="0 -1 0"/>
      <geom name="block" type="mesh" mesh="block" friction="{mu_g}" {ground_sol}/>
    </body>
{chr(10).join(nodes)}
  </worldbody>
  <deformable>
    <flex name="tool" dim="3" radius="0" body="{" ".join(f"n{i}" for i in range(len(grid.ref)))}"
          element="{" ".join(map(str, grid.tets.ravel()))}">
      <elasticity young="{spec.tool_youngs_modulus:.17g}" poisson="{spec.tool_poissons_ratio:.17g}"
                  damping="{o.damping:.17g}"/>
      <contact priority="1" friction="{spec.mu_tool:.17g} 0.005 0.0001" selfcollide="none"
               solref="{_fmt(o.tool_solref)}" solimp="{_fmt(o.tool_solimp)}"/>
    </flex>
  </deformable>
</mujoco>
"""


class MujocoFlexBackend(SingleWorldBackend):
    """One MuJoCo world per episode; see the module docstring for the model."""

    name = "mujoco"

    def __init__(self, cfg: GenerationConfig):
        super().__init__(cfg)
        self.opts = cfg.sim.mujoco
        self.substeps, self.dt = substeps_per_period(cfg.policy.control_period, self.opts.dt)

    @staticmethod
    def versions() -> dict[str, str]:
        return {"mujoco": mujoco.__version__}

    def settings(self) -> dict[str, object]:
        o, t = self.opts, self.cfg.tool
        grid = ToolGrid(t.size, t.cells, t.density)
        return {
            "dt": self.dt,
            "substeps_per_control_period": self.substeps,
            "integrator": "discrete",
            "solver": o.solver,
            "iterations": o.iterations,
            "cone": "elliptic",
            "impratio": o.impratio,
            "tool_model": "raw <flex dim=3>: 6 tetrahedra per hex cell, 3 world slides per node",
            "tool_cells_per_edge": t.cells,
            "tool_nodes": len(grid.ref),
            "tool_tetrahedra": len(grid.tets),
            "tool_pinned_nodes": int(grid.pinned.sum()),
            "elasticity_damping": o.damping,
            "grip_armature": o.armature,
            "tool_solref": list(o.tool_solref),
            "tool_solimp": list(o.tool_solimp),
            "ground_solref": list(o.ground_solref),
            "ground_solimp": list(o.ground_solimp),
        }

    # -- building --------------------------------------------------------------------------
    def _reset_one(self, spec: EpisodeSpec) -> StepResult:
        self.spec = spec
        self.grid = grid = ToolGrid(spec.tool_size, spec.tool_cells, spec.tool_density)
        xml = build_mjcf(spec, self.cfg, self.dt, grid)
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.data = d = mujoco.MjData(m)
        self.block_q = int(m.jnt_qposadr[m.joint("block_x").id])
        self.block_v = int(m.jnt_dofadr[m.joint("block_x").id])
        self.block_body = m.body("block").id
        self.ground_geom = m.geom("ground").id
        self.block_geom = m.geom("block").id
        self.block_offset = np.array([spec.block_pose0[0], spec.block_pose0[1], 0.0])
        node_body = np.array([m.body(f"n{i}").id for i in np.flatnonzero(grid.pinned)])
        self.pin_qpos = m.body_jntadr[node_body][:, None] + np.arange(3)  # one dof per joint
        self.pin_qpos = m.jnt_qposadr[self.pin_qpos]
        self.pin_dofs = m.body_dofadr[node_body][:, None] + np.arange(3)
        self.pin_ref = grid.world(spec.ee_pose0)[grid.pinned]  # body positions at qpos = 0
        self.pin_local = grid.ref[grid.pinned]
        self.acc = PeriodMean(spec.num_vertices)
        self.time = -spec.settle_time
        self.step_index = 0

        d.qpos[self.block_q + 2] = spec.block_pose0[2]
        self.ee_pose = np.asarray(spec.ee_pose0, float).copy()
        settle = round(spec.settle_time / self.dt)
        keep = min(self.substeps, settle)  # step 0's forces: the last control period of settling
        self._substeps = []
        for k in range(settle):
            if k == settle - keep:
                self._substeps.clear()
            self._set_grip(self.ee_pose, np.zeros(3))
            self._substep()
        self._flush()
        self.time = 0.0
        return self._result()

    # -- stepping --------------------------------------------------------------------------
    def _step_one(self, action: np.ndarray) -> StepResult:
        start = self.ee_pose.copy()
        vel = action / self.cfg.policy.control_period
        self.acc.reset()
        for k in range(self.substeps):
            self._set_grip(start + action * (k / self.substeps), vel)
            self._substep()
        self._flush()
        self.ee_pose = start + action
        self.step_index += 1
        self.time = self.step_index * self.cfg.policy.control_period
        return self._result()

    def _set_grip(self, pose: np.ndarray, vel: np.ndarray) -> None:
        """Put the pinned nodes where the gripper pose (x, z, θ) holds them, moving with the
        gripper velocity (ẋ, ż, θ̇): v = v_g + θ̇ (−r_z, 0, r_x) for r from the gripper origin."""
        c, s = np.cos(pose[2]), np.sin(pose[2])
        local = self.pin_local  # (k, 3) in the gripper frame
        p = np.empty_like(local)
        p[:, 0] = pose[0] + c * local[:, 0] - s * local[:, 2]
        p[:, 1] = local[:, 1]
        p[:, 2] = pose[1] + s * local[:, 0] + c * local[:, 2]
        v = np.zeros_like(local)
        v[:, 0] = vel[0] - vel[2] * (p[:, 2] - pose[1])
        v[:, 2] = vel[1] + vel[2] * (p[:, 0] - pose[0])
        self.data.qpos[self.pin_qpos] = p - self.pin_ref
        self.data.qvel[self.pin_dofs] = v

    def _substep(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_step(m, d)
        for w in _BAD_WARNINGS:
            if d.warning[w].number:
                raise SimulationFailure(
                    f"MuJoCo {mujoco.mjtWarning(w).name} in the control period from "
                    f"t = {self.time:.3f} s (simulation unstable)"
                )
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise SimulationFailure("non-finite MuJoCo state (simulation exploded)")
        self._record()

    def _record(self) -> None:
        """Keep this substep's block contacts (copies of MuJoCo's arrays) for `_flush`. After
        mj_step the contacts and xpos belong to the configuration the step started from."""
        d = self.data
        con = d.contact
        geom = con.geom
        ids = np.flatnonzero((geom == self.block_geom).any(1))
        depth = max(0.0, -float(con.dist.min())) if d.ncon else 0.0
        self._substeps.append(
            (
                d.xpos[self.block_body, [0, 2]],
                d.xmat[self.block_body, [0, 6]],  # cos θ, sin θ
                geom[ids],
                con.pos[ids][:, [0, 2]],
                con.frame[ids],
                contact_forces(d, ids),
                depth,
            )
        )

    def _flush(self) -> None:
        """Turn the recorded substeps into labels (world frame) and add each to the period
        means: ground contacts grouped per polygon vertex, the tool's wrench about the CoM
        and its normal-force-weighted contact centroid. Batched over the period for speed."""
        subs, self._substeps = self._substeps, []
        if not subs:
            return
        com, cs, geom, pos, frame, force, depth = zip(*subs, strict=True)
        counts = np.array([len(g) for g in geom])
        geom, pos, force = np.concatenate(geom), np.concatenate(pos), np.concatenate(force)
        frames = np.concatenate(frame).reshape(-1, 3, 3)
        # world force of side 0 on side 1 (frame rows: normal, tangents); the block on either
        f_world = np.einsum("nji,nj->ni", frames, force)[:, [0, 2]]
        f_world[geom[:, 0] == self.block_geom] *= -1
        ground = (geom == self.ground_geom).any(1)
        normal = np.where(ground, 0.0, np.maximum(force[:, 0], 0.0))
        starts = np.concatenate([[0], np.cumsum(counts)])
        for j, (c, (cos, sin)) in enumerate(zip(com, cs, strict=True)):
            sl = slice(starts[j], starts[j + 1])
            g, p, f, w = ground[sl], pos[sl], f_world[sl], normal[sl]
            verts = self.spec.vertices @ np.array([[cos, sin], [-sin, cos]]) + c
            env = group_by_vertex(p[g], f[g], verts)[0]
            wrench = wrench_about(p[~g], f[~g], c)
            weight = float(w.sum())
            centroid = (w @ p) / weight if weight > CONTACT_FORCE_EPS else None
            self.acc.add(env, wrench, centroid, weight, depth[j])

    def _result(self) -> StepResult:
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        r = self.acc.result()
        pose = d.qpos[self.block_q : self.block_q + 3] + self.block_offset
        return StepResult(
            time=self.time,
            ee_pose=self.ee_pose.copy(),
            block_pose=pose.copy(),
            block_velocity=d.qvel[self.block_v : self.block_v + 3].copy(),
            env_force=r["env_force"],
            vertex_contact=r["vertex_contact"],
            tool_wrench=r["tool_wrench"],
            tool_centroid=r["tool_centroid"],
            tool_in_contact=r["tool_in_contact"],
            max_penetration=float(r["max_penetration"]),
            tool_surface_vertices=d.flexvert_xpos[self.grid.surface_nodes].copy(),
            tool_surface_triangles=self.grid.surface_tris.copy(),
            diagnostics={"contacts": float(d.ncon)},
        )
