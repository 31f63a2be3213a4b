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

from sims.backends.base import SimulationFailure, SingleWorldBackend, StepResult, ThreadedWorlds
from sims.config import GenerationConfig
from sims.frames import cross2
from sims.labels import PeriodMean
from sims.scene import EpisodeSpec
from sims.tool import Tool, gripper_to_world, penetration_depths, substeps_per_period

_LOG = logging.getLogger(__name__)
# MuJoCo's own warning sink prints and appends to MUJOCO_LOG.TXT in the working directory.
mujoco.set_mju_user_warning(lambda msg: _LOG.warning("MuJoCo: %s", msg))

_GRIPPER_MASS = 1.0
"""kg of the gripper body; its joints' armature (sim.mujoco.armature, 1e4) makes it kinematic:
the tool's ~2 N move it by < 1 µm over a control period."""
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


INTERPOLATED_TOP = {"trilinear": 1, "quadratic": 2}
"""Index of the top layer of an interpolated flex's control-node grid (2³ or 3³ nodes)."""

TOOL_MODELS = {
    "full": "raw <flex dim=3>: 6 tetrahedra per hex cell, 3 world slides per node",
    "trilinear": "<flexcomp type=grid dim=3 dof=trilinear>: 8 control nodes, the top 4 pinned; "
    "contacts on the tool mesh's surface",
    "quadratic": "<flexcomp type=grid dim=3 dof=quadratic>: 27 control nodes, the top 9 pinned; "
    "contacts on the tool mesh's surface",
}
"""The manifest's `tool_model` of each `sim.mujoco.tool_dof`: the flex that ran."""


def _tool_xml(spec: EpisodeSpec, cfg: GenerationConfig, tool: Tool) -> tuple[str, str, str]:
    """(in the gripper body, in the world body, deformable section) MJCF of the tool. The
    gripper body carries the held part. `tool_dof = "full"`: a raw flex on the tool's mesh,
    its held nodes bodies fixed in the gripper, its free nodes bodies on three world slides
    (the tool's lumped masses). "trilinear" / "quadratic": a `flexcomp` grid over the same
    nodes inside the gripper body, its top layer of control nodes pinned (the whole top
    face; MuJoCo lumps the mass onto the control nodes)."""
    o = cfg.sim.mujoco
    # The backend's own effective material (sim.mujoco.youngs_scale, poissons_ratio; 1 and
    # None reproduce the tool's E and ν exactly).
    young = spec.tool_youngs_modulus * o.youngs_scale
    poisson = spec.tool_poissons_ratio if o.poissons_ratio is None else o.poissons_ratio
    elasticity = (
        f'<elasticity young="{young:.17g}" poisson="{poisson:.17g}" damping="{o.damping:.17g}"/>'
    )
    contact = (
        f'<contact priority="1" friction="{spec.mu_tool:.17g} 0.005 0.0001" selfcollide="none" '
        f'solref="{_fmt(o.tool_solref)}" solimp="{_fmt(o.tool_solimp)}"/>'
    )
    if o.tool_dof != "full":
        if not tool.held.sum() == (tool.cells + 1) ** 2:
            raise SimulationFailure(
                f"sim.mujoco.tool_dof = {o.tool_dof!r} holds the whole top face only; "
                f"tool.grip_width = {tool.grip_width} m < tool.size = {tool.size} m needs "
                "tool_dof = 'full' or 'quadratic' with the whole face"
            )
        n, h, top = tool.cells + 1, tool.size / tool.cells, INTERPOLATED_TOP[o.tool_dof]
        body = (
            f'      <flexcomp name="tool" type="grid" dim="3" dof="{o.tool_dof}" '
            f'count="{n} {n} {n}" spacing="{h:.17g} {h:.17g} {h:.17g}" '
            f'pos="0 0 {-tool.size / 2:.17g}" mass="{tool.mass:.17g}" radius="0">\n'
            f"        {elasticity}\n        {contact}\n"
            f'        <pin gridrange="0 0 {top}  {top} {top} {top}"/>\n'
            "      </flexcomp>"
        )
        return body, "", ""
    held, free = [], []
    world = gripper_to_world(spec.ee_pose0, tool.nodes)
    for i, (local, p, mass) in enumerate(zip(tool.nodes, world, tool.node_mass, strict=True)):
        inertial = f'<inertial pos="0 0 0" mass="{mass:.17g}" diaginertia="1e-9 1e-9 1e-9"/>'
        if tool.held[i]:
            held.append(f'      <body name="n{i}" pos="{_fmt(local)}">{inertial}</body>')
        else:
            free.append(
                f'    <body name="n{i}" pos="{_fmt(p)}">{inertial}'
                '<joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 1 0"/>'
                '<joint type="slide" axis="0 0 1"/></body>'
            )
    names = " ".join(f"n{i}" for i in range(len(tool.nodes)))
    deformable = (
        f'  <deformable>\n    <flex name="tool" dim="3" radius="0" body="{names}" '
        f'element="{" ".join(map(str, tool.tets.ravel()))}">\n'
        f"      {elasticity}\n      {contact}\n    </flex>\n  </deformable>"
    )
    return "\n".join(held), "\n".join(free), deformable


def build_mjcf(
    spec: EpisodeSpec,
    cfg: GenerationConfig,
    dt: float,
    tool: Tool,
    gripper_pose: np.ndarray | None = None,
) -> str:
    """MJCF text of one episode's scene (see the module docstring): the gripper body at
    `gripper_pose` (x, z, θ; default spec.ee_pose0) with its joints at zero, the tool
    undeformed in it, the block at spec.block_pose0 (hinge qpos = θ0). MuJoCo Warp compiles
    every world's gripper at one pose and places it with the joints (`mujoco_warp.py`)."""
    o = cfg.sim.mujoco
    half = spec.depth / 2
    prism = np.concatenate([np.insert(spec.vertices, 1, y, axis=1) for y in (-half, half)])
    inertia = np.asarray(spec.inertia, float)
    full = [*np.diag(inertia), inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    x0, z0, _ = spec.block_pose0
    gx, gz, gth = spec.ee_pose0 if gripper_pose is None else gripper_pose
    # The gripper body starts at ee_pose0 with its joints at zero (the flex's rest shape is
    # the compiled one): a rotation by θ0 about −y.
    quat = _fmt([np.cos(gth / 2), 0.0, -np.sin(gth / 2), 0.0])
    # Joint axes are in the body frame: the slides must run along world x and z.
    ax_x = _fmt([np.cos(gth), 0.0, -np.sin(gth)])
    ax_z = _fmt([np.sin(gth), 0.0, np.cos(gth)])
    in_gripper, in_world, deformable = _tool_xml(spec, cfg, tool)
    arm = f'armature="{o.armature:.17g}"'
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
    <body name="gripper" pos="{gx:.17g} 0 {gz:.17g}" quat="{quat}" gravcomp="1">
      <inertial pos="0 0 0" mass="{_GRIPPER_MASS}" diaginertia="1e-4 1e-4 1e-4"/>
      <joint name="grip_x" type="slide" axis="{ax_x}" {arm}/>
      <joint name="grip_z" type="slide" axis="{ax_z}" {arm}/>
      <joint name="grip_theta" type="hinge" axis="0 -1 0" {arm}/>
{in_gripper}
    </body>
{in_world}
  </worldbody>
{deformable}
</mujoco>
"""


class MujocoFlexBackend(SingleWorldBackend):
    """One MuJoCo world (one episode at a time); see the module docstring for the model."""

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
            "tool_model": TOOL_MODELS[o.tool_dof],
            "elasticity_damping": o.damping,
            "youngs_scale": o.youngs_scale,
            "poissons_ratio": o.poissons_ratio,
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
        try:
            self.model = m = mujoco.MjModel.from_xml_string(xml)
        except ValueError as err:
            raise SimulationFailure(
                f"MuJoCo could not compile the {self.opts.tool_dof} tool: {err}"
            ) from None
        self.data = d = mujoco.MjData(m)
        self.block_q = int(m.jnt_qposadr[m.joint("block_x").id])
        self.block_v = int(m.jnt_dofadr[m.joint("block_x").id])
        self.block_body = m.body("block").id
        self.ground_geom = m.geom("ground").id
        self.block_geom = m.geom("block").id
        self.block_offset = np.array([spec.block_pose0[0], spec.block_pose0[1], 0.0])
        grip = [m.joint(f"grip_{k}") for k in ("x", "z", "theta")]
        self.grip_q = np.array([int(j.qposadr[0]) for j in grip])
        self.grip_v = np.array([int(j.dofadr[0]) for j in grip])
        self.grip_offset = np.asarray(spec.ee_pose0, float).copy()  # joint zero
        self.acc = PeriodMean(spec.num_vertices)
        self.time = -spec.settle_time
        self.step_index = 0

        d.qpos[self.block_q + 2] = spec.block_pose0[2]
        self.ee_pose = np.asarray(spec.ee_pose0, float).copy()
        self._set_grip(self.ee_pose, np.zeros(3))
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        self.node_of = self._match_nodes(
            d.flexvert_xpos, gripper_to_world(self.ee_pose, tool.nodes)
        )
        settle = round(spec.settle_time / self.dt)
        keep = min(self.substeps, settle)  # step 0's forces: the last control period of settling
        self._substeps = []
        for k in range(settle):
            if k == settle - keep:
                self._substeps.clear()
            self._substep()
        self._flush()
        self.time = 0.0
        return self._result()

    @staticmethod
    def _match_nodes(flexvert: np.ndarray, nodes: np.ndarray) -> np.ndarray:
        """Index into MuJoCo's flex vertices of each tool node (n,), matched by rest position
        (a `flexcomp` numbers its grid its own way)."""
        dist = np.linalg.norm(nodes[:, None, :] - flexvert[None], axis=-1)
        index = np.argmin(dist, axis=1)
        if dist[np.arange(len(nodes)), index].max() > 1e-9 or len(set(index)) != len(nodes):
            raise SimulationFailure("MuJoCo's flex vertices do not match the tool's nodes")
        return index

    # -- stepping --------------------------------------------------------------------------
    def _step_one(self, action: np.ndarray) -> StepResult:
        if not np.all(np.isfinite(action)):
            raise SimulationFailure(f"non-finite action {action} (bad input)")
        start = self.ee_pose.copy()
        self.acc.reset()
        self._set_grip(start, action / self.cfg.policy.control_period)
        for _ in range(self.substeps):
            self._substep()
        self._flush()
        self.ee_pose = start + action
        self.step_index += 1
        self.time = self.step_index * self.cfg.policy.control_period
        return self._result()

    def _set_grip(self, pose: np.ndarray, vel: np.ndarray) -> None:
        """Start a control period: the gripper body at pose (x, z, θ), moving at the constant
        planar velocity (ẋ, ż, θ̇). Its joints' armature keeps it on that path to < 1 µm
        without Python in the substeps; the held nodes ride in it."""
        self.data.qpos[self.grip_q] = pose - self.grip_offset
        self.data.qvel[self.grip_v] = vel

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
        n_sub, nv = len(subs), self.spec.num_vertices
        sub = np.repeat(np.arange(n_sub), counts)  # substep of each contact
        com, cs = np.array(com), np.array(cs)  # (S, 2) CoM x, z; (S, 2) cos θ, sin θ
        cos, sin = cs[:, 0, None], cs[:, 1, None]
        v = self.spec.vertices
        verts = np.stack(  # (S, V, 2) polygon in the world per substep
            [
                com[:, None, 0] + cos * v[None, :, 0] - sin * v[None, :, 1],
                com[:, None, 1] + sin * v[None, :, 0] + cos * v[None, :, 1],
            ],
            -1,
        )
        env = np.zeros((n_sub, nv, 2))
        g = np.flatnonzero(ground)
        nearest = np.argmin(np.linalg.norm(pos[g, None, :] - verts[sub[g]], axis=-1), axis=1)
        np.add.at(env, (sub[g], nearest), f_world[g])
        t = np.flatnonzero(~ground)
        r = pos[t] - com[sub[t]]
        wrench = np.zeros((n_sub, 3))
        np.add.at(wrench, sub[t], np.c_[f_world[t], cross2(r, f_world[t])])
        weight = np.bincount(sub, weights=normal, minlength=n_sub)
        moment = np.zeros((n_sub, 2))
        np.add.at(moment, sub, normal[:, None] * pos)
        centroid = np.zeros((n_sub, 2))
        np.divide(moment, weight[:, None], out=centroid, where=weight[:, None] > 0)
        poses = np.c_[com, np.arctan2(cs[:, 1], cs[:, 0])]
        depth = penetration_depths(np.array(nodes), poses, v, self.spec.depth / 2)
        self.acc.add_many(env, wrench, centroid, weight, depth)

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
            tool_surface_vertices=d.flexvert_xpos[self.node_of[self.tool.surface_nodes]].copy(),
            tool_surface_triangles=self.tool.surface_triangles.copy(),
        )


class MujocoBackend(ThreadedWorlds):
    """The MuJoCo backend: `sim.mujoco.worlds` MuJoCo worlds advanced together on threads of
    one process (MuJoCo releases the GIL while it steps); each world is a MujocoFlexBackend."""

    name = "mujoco"
    world_cls = MujocoFlexBackend

    def __init__(self, cfg: GenerationConfig):
        super().__init__(cfg, cfg.sim.mujoco.worlds)

    @staticmethod
    def versions() -> dict[str, str]:
        return MujocoFlexBackend.versions()
