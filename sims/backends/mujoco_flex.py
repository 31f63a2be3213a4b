"""MuJoCo backend: the tool is a 3D flex (Saint Venant–Kirchhoff FEM) on the tool's
tetrahedral mesh, the block a convex prism mesh on planar joints, the ground a plane. One
MuJoCo model per episode, built as an MJCF string.

World frame: x along the table, z up, y depth. Model:
- tool (`sims.tool.Tool`: mesh, lumped masses, grip): one point-mass body per mesh node on
  three world-axis slides (MuJoCo's fast path for flex stiffness: 3×3 vertex blocks), the
  mesh's tetrahedra as the flex elements. The held nodes (the top-face nodes inside the grip)
  carry a large armature and gravity compensation and their qpos/qvel are written every
  substep from the gripper pose, so the grip follows the commanded path exactly (linear in
  (x, z, θ) within a control period).
- block: body on slide x, slide z, hinge (axis 0 −1 0, so its angle is θ CCW in x–z) at its
  CoM with the spec's mass and inertia; a convex prism mesh extruded over y ∈ ±depth/2.
- friction: ground and block geoms carry μ_ground (geom–geom uses the max); the flex has
  contact priority 1, so μ_tool and its solref/solimp apply to tool–block contacts.
  MuJoCo's friction is a soft constraint whose slip under a tangential load grows as the
  contact's mass shrinks; `impratio` (MujocoOptions) stiffens friction against the normal
  direction (elliptic cones) without changing μ.
Forces come from `mj_contactForce` (contact frame → world) and are averaged over each
control period with `sims.labels.PeriodMean`.
"""

from __future__ import annotations

import logging

import mujoco  # the simulator: this module is imported only when the backend is asked for
import numpy as np

from sims.backends.base import SimulationFailure, SingleWorldBackend, StepResult
from sims.config import GenerationConfig
from sims.labels import CONTACT_FORCE_EPS, PeriodMean, group_by_vertex, wrench_about
from sims.scene import EpisodeSpec
from sims.tool import (
    Tool,
    gripper_point_velocity,
    gripper_to_world,
    penetration_depth,
    substeps_per_period,
)

_LOG = logging.getLogger(__name__)
# MuJoCo's own warning sink prints and appends to MUJOCO_LOG.TXT in the working directory.
mujoco.set_mju_user_warning(lambda msg: _LOG.warning("MuJoCo: %s", msg))

_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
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


def build_mjcf(spec: EpisodeSpec, cfg: GenerationConfig, dt: float, tool: Tool) -> str:
    """MJCF text of one episode's scene (see the module docstring); tool nodes start
    undeformed at spec.ee_pose0, the block at spec.block_pose0 (hinge qpos = θ0)."""
    o = cfg.sim.mujoco
    half = spec.depth / 2
    prism = np.concatenate([np.insert(spec.vertices, 1, y, axis=1) for y in (-half, half)])
    inertia = np.asarray(spec.inertia, float)
    full = [*np.diag(inertia), inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    x0, z0, _ = spec.block_pose0
    nodes = []
    world = gripper_to_world(spec.ee_pose0, tool.nodes)
    for i, (p, mass, pin) in enumerate(zip(world, tool.node_mass, tool.held, strict=True)):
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
    <flex name="tool" dim="3" radius="0" body="{" ".join(f"n{i}" for i in range(len(tool.nodes)))}"
          element="{" ".join(map(str, tool.tets.ravel()))}">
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
        o = self.opts
        return {
            "dt": self.dt,
            "substeps_per_control_period": self.substeps,
            "integrator": "discrete",
            "solver": o.solver,
            "iterations": o.iterations,
            "cone": "elliptic",
            "impratio": o.impratio,
            "tool_model": "raw <flex dim=3>: 6 tetrahedra per hex cell, 3 world slides per node",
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
        self.tool = tool = Tool.from_spec(spec)
        xml = build_mjcf(spec, self.cfg, self.dt, tool)
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.data = d = mujoco.MjData(m)
        self.block_q = int(m.jnt_qposadr[m.joint("block_x").id])
        self.block_v = int(m.jnt_dofadr[m.joint("block_x").id])
        self.block_body = m.body("block").id
        self.ground_geom = m.geom("ground").id
        self.block_geom = m.geom("block").id
        self.block_offset = np.array([spec.block_pose0[0], spec.block_pose0[1], 0.0])
        node_body = np.array([m.body(f"n{i}").id for i in np.flatnonzero(tool.held)])
        self.pin_qpos = m.body_jntadr[node_body][:, None] + np.arange(3)  # one dof per joint
        self.pin_qpos = m.jnt_qposadr[self.pin_qpos]
        self.pin_dofs = m.body_dofadr[node_body][:, None] + np.arange(3)
        self.pin_ref = gripper_to_world(spec.ee_pose0, tool.nodes[tool.held])  # at qpos = 0
        self.pin_local = tool.nodes[tool.held]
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
        p = gripper_to_world(pose, self.pin_local)
        v = gripper_point_velocity(pose, vel, p)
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
        self._substeps.append(
            (
                d.xpos[self.block_body, [0, 2]],
                d.xmat[self.block_body, [0, 6]],  # cos θ, sin θ
                geom[ids],
                con.pos[ids][:, [0, 2]],
                con.frame[ids],
                contact_forces(d, ids),
                d.flexvert_xpos.copy(),
            )
        )

    def _flush(self) -> None:
        """Turn the recorded substeps into labels (world frame) and add each to the period
        means: ground contacts grouped per polygon vertex, the tool's wrench about the CoM
        and its normal-force-weighted contact centroid. Batched over the period for speed."""
        subs, self._substeps = self._substeps, []
        if not subs:
            return
        com, cs, geom, pos, frame, force, nodes = zip(*subs, strict=True)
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
            depth = penetration_depth(nodes[j], verts, self.spec.depth / 2)
            self.acc.add(env, wrench, centroid, weight, depth)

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
            tool_surface_vertices=d.flexvert_xpos[self.tool.surface_nodes].copy(),
            tool_surface_triangles=self.tool.surface_triangles.copy(),
        )
