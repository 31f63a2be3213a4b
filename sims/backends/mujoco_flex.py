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
A control period runs without Python between its substeps: `mujoco.rollout` steps them in C
(releasing the GIL, so the threaded worlds of `MujocoBackend` run in parallel) and records,
per substep, contact sensors — the block–ground contacts and all the block's contacts
(`mj_contactForce` in each contact's frame, its position, normal and tangent) — and frame
sensors (the block's CoM and x axis, the tool's control nodes). `_add_substeps` turns those
rows into the period's labels in a few array operations, contact by contact in MuJoCo's
contact order, exactly as a loop over `data.contact` would (tests/test_backend_mujoco.py
compares the two), and averages them with `sims.labels.PeriodMean`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import mujoco  # the simulator: this module is imported only when the backend is asked for
import numpy as np
from mujoco import rollout as mujoco_rollout

from sims.backends.base import SimulationFailure, SingleWorldBackend, StepResult, ThreadedWorlds
from sims.config import GenerationConfig
from sims.frames import cross3
from sims.labels import PeriodMean
from sims.scene import EpisodeSpec
from sims.tool import (
    Tool,
    gripper_to_world,
    penetration_depths,
    substeps_per_period,
    world_to_gripper,
)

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


def _fmt(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(values))


INTERPOLATED_TOP = {"trilinear": 1, "quadratic": 2}
"""Index of the top layer of an interpolated flex's control-node grid (2³ or 3³ nodes)."""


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


CONTACT_DATA = ("FOUND", "FORCE", "POS", "NORMAL", "TANGENT")
"""What the contact sensors report per contact slot, in MuJoCo's `mjtConDataField` order:
found (1: how many contacts matched), force in the contact frame (3: normal, tangent 1,
tangent 2; N), position (3, m, world), normal (3) and first tangent (3) of the frame, both
oriented away from the sensor's first object (the block)."""
SLOT = 13
"""Sensor values per contact slot (the sizes of CONTACT_DATA)."""
GROUND_SLOTS = 8
"""Block–ground contacts one substep can report (a prism on the plane gives ≤ 4)."""
CONTACTS_PER_FACE_NODE = 4
"""Sensor slots for the tool's contacts per node of one cube face: the tool's contacts with the
block grow with the mesh (≤ 38 seen at 3 cells, 110 at 6, i.e. ≤ 2.3 per node of the pressed
face). More contacts than slots raise a SimulationFailure, never a silent cut."""


def block_contact_slots(tool: Tool) -> int:
    """Slots of the all-block contact sensor: the ground's and the tool's contacts."""
    return GROUND_SLOTS + CONTACTS_PER_FACE_NODE * (tool.cells + 1) ** 2


NODE_MATCH_TOL = 1e-12
"""m: the tool's nodes rebuilt from MuJoCo's control nodes (trilinear/quadratic flex) must
equal MuJoCo's own flex vertices to rounding, or the penetration check would look elsewhere."""
_FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _lagrange(s: np.ndarray, i: np.ndarray, order: int) -> np.ndarray:
    """1-D Lagrange basis of `order` (1 or 2) on equally spaced nodes of [0, 1]: node i at s."""
    if order == 1:
        return np.where(i == 0, 1.0 - s, s)
    return np.select([i == 0, i == 1], [2 * s * s - 3 * s + 1, 4 * (s - s * s)], 2 * s * s - s)


def interpolation_weights(vertices: np.ndarray, nodes: np.ndarray, order: int) -> np.ndarray:
    """(n, k) weights W with vertices = W @ nodes for an interpolated flex whose k = (order+1)³
    control nodes (k, 3) span the box of the n vertices (n, 3), both in the same frame at rest:
    the tensor-product Lagrange basis MuJoCo uses for `dof="trilinear"` / `"quadratic"`."""
    lo, hi = nodes.min(0), nodes.max(0)
    index = np.rint((nodes - lo) / (hi - lo) * order).astype(int)  # (k, 3) grid index
    xi = (vertices - lo) / (hi - lo)  # (n, 3) in [0, 1]³
    return np.prod(_lagrange(xi[:, None, :], index[None], order), axis=-1)


@dataclass(frozen=True)
class _Sensors:
    """Where the period's per-substep quantities sit in a row of `sensordata`.

    Fields: ground, block: slices of the block–ground and all-block contact sensors
    (GROUND_SLOTS / `block_contact_slots` slots of SLOT values); block_pos, block_xaxis:
    slices of the block frame's origin (its CoM) and x axis (cos θ, ·, sin θ), world; nodes:
    slice of the tool's control-node positions (k × 3, world); weights: (n, k) map from control
    nodes to the tool's n mesh nodes (identity for the full flex)."""

    ground: slice
    block: slice
    block_pos: slice
    block_xaxis: slice
    nodes: slice
    weights: np.ndarray


class MujocoFlexBackend(SingleWorldBackend):
    """One MuJoCo world (one episode at a time); see the module docstring for the model.

    A control period runs in C: `mujoco.rollout` steps its substeps (with the GIL released,
    so threaded worlds run in parallel) and records each substep's sensors — the block's
    contacts, its frame and the tool's control nodes —, from which `_add_substeps` computes
    the period's labels in a few array operations."""

    name = "mujoco"

    def __init__(self, cfg: GenerationConfig):
        super().__init__(cfg)
        self.opts = cfg.sim.mujoco
        self.substeps, self.dt = substeps_per_period(cfg.policy.control_period, self.opts.dt)
        self._rollout = mujoco_rollout.Rollout(nthread=0)  # on the calling thread
        self._node_layout: dict[tuple, list[tuple[str, np.ndarray]]] = {}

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
            "youngs_scale": o.youngs_scale,
            "poissons_ratio": o.poissons_ratio,
            "grip_armature": o.armature,
            "tool_solref": list(o.tool_solref),
            "tool_solimp": list(o.tool_solimp),
            "ground_solref": list(o.ground_solref),
            "ground_solimp": list(o.ground_solimp),
            "substep_loop": "mujoco.rollout with contact and frame sensors (no Python per substep)",
        }

    def close(self) -> None:
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None

    # -- building --------------------------------------------------------------------------
    def _control_nodes(self, xml: str, tool: Tool) -> list[tuple[str, np.ndarray]]:
        """(body name, position in that body) of each node the flex moves: every mesh node
        for the full flex (in tool node order), the control nodes of an interpolated one. The
        same for every episode of one tool, so compiled once per tool."""
        key = (self.opts.tool_dof, tool)
        if key not in self._node_layout:
            if self.opts.tool_dof == "full":
                layout = [(f"n{i}", np.zeros(3)) for i in range(len(tool.nodes))]
            else:
                m = mujoco.MjModel.from_xml_string(xml)
                local = m.flex_node.reshape(-1, 3)
                layout = [(m.body(b).name, local[k]) for k, b in enumerate(m.flex_nodebodyid)]
            self._node_layout[key] = layout
        return self._node_layout[key]

    def _build(self, xml: str, tool: Tool) -> tuple[mujoco.MjModel, _Sensors]:
        """The episode's model with the sensors a period is recorded from (`_Sensors`)."""
        s = mujoco.MjSpec.from_string(xml)
        t, o = mujoco.mjtSensor, mujoco.mjtObj
        layout = self._control_nodes(xml, tool)
        for k, (body, local) in enumerate(layout):
            s.body(body).add_site(name=f"drc_node{k}", pos=local)
            s.add_sensor(
                name=f"drc_node{k}",
                type=t.mjSENS_FRAMEPOS,
                objtype=o.mjOBJ_SITE,
                objname=f"drc_node{k}",
            )
        for name, kind in (("block_pos", t.mjSENS_FRAMEPOS), ("block_xaxis", t.mjSENS_FRAMEXAXIS)):
            s.add_sensor(name=name, type=kind, objtype=o.mjOBJ_XBODY, objname="block")
        fields = sum(
            1 << int(getattr(mujoco.mjtConDataField, f"mjCONDATA_{f}")) for f in CONTACT_DATA
        )
        s.add_sensor(
            name="ground_contacts",
            type=t.mjSENS_CONTACT,
            objtype=o.mjOBJ_GEOM,
            objname="block",
            reftype=o.mjOBJ_GEOM,
            refname="ground",
            intprm=[fields, 0, GROUND_SLOTS],
        )
        s.add_sensor(
            name="block_contacts",
            type=t.mjSENS_CONTACT,
            objtype=o.mjOBJ_BODY,
            objname="block",
            intprm=[fields, 0, block_contact_slots(tool)],
        )
        m = s.compile()

        def at(name: str) -> slice:
            sensor = m.sensor(name)
            return slice(int(sensor.adr[0]), int(sensor.adr[0] + sensor.dim[0]))

        k = len(layout)
        first = int(m.sensor("drc_node0").adr[0])
        sensors = _Sensors(
            ground=at("ground_contacts"),
            block=at("block_contacts"),
            block_pos=at("block_pos"),
            block_xaxis=at("block_xaxis"),
            nodes=slice(first, first + 3 * k),
            weights=np.eye(k),
        )
        return m, sensors

    def _reset_one(self, spec: EpisodeSpec) -> StepResult:
        self.spec = spec
        self.tool = tool = Tool.from_spec(spec)
        xml = build_mjcf(spec, self.cfg, self.dt, tool)
        try:
            self.model, self.sensors = m, _ = self._build(xml, tool)
        except ValueError as err:
            raise SimulationFailure(
                f"MuJoCo could not compile the {self.opts.tool_dof} tool: {err}"
            ) from None
        self.data = d = mujoco.MjData(m)
        self.block_q = int(m.jnt_qposadr[m.joint("block_x").id])
        self.block_v = int(m.jnt_dofadr[m.joint("block_x").id])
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
        world_nodes = gripper_to_world(self.ee_pose, tool.nodes)
        self.node_of = self._match_nodes(d.flexvert_xpos, world_nodes)
        sites = [m.site(f"drc_node{k}").id for k in range(len(self.sensors.weights))]
        self._fit_interpolation(d.site_xpos[sites], world_nodes)
        settle = round(spec.settle_time / self.dt)
        keep = min(self.substeps, settle)  # step 0's forces: the last control period of settling
        if settle:
            self._add_substeps(self._advance(settle)[settle - keep :])
        self.time = 0.0
        return self._result()

    def _fit_interpolation(self, control: np.ndarray, tool_nodes: np.ndarray) -> None:
        """Set the map from the flex's control nodes (k, 3) to the tool's mesh nodes (n, 3)
        (world, at rest) and check it against MuJoCo's own flex vertices."""
        order = {"full": 0, "trilinear": 1, "quadratic": 2}[self.opts.tool_dof]
        if order:
            pose = self.ee_pose
            weights = interpolation_weights(
                world_to_gripper(pose, tool_nodes), world_to_gripper(pose, control), order
            )
            self.sensors = replace(self.sensors, weights=weights)
        rebuilt = self.sensors.weights @ control
        miss = np.abs(rebuilt - self.data.flexvert_xpos[self.node_of]).max()
        if miss > NODE_MATCH_TOL:
            raise SimulationFailure(
                f"the tool's nodes rebuilt from MuJoCo's {self.opts.tool_dof} flex are "
                f"{miss:.3g} m off its vertices (> {NODE_MATCH_TOL} m)"
            )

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
        self._add_substeps(self._advance(self.substeps))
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

    def _advance(self, nstep: int) -> np.ndarray:
        """Step `nstep` substeps in C and return their sensor rows (nstep, nsensordata), each
        of the configuration its substep started from (as mj_step leaves xpos and contacts).
        The solver's warm start is carried, so this is bitwise an mj_step loop."""
        m, d = self.model, self.data
        start = np.empty(mujoco.mj_stateSize(m, _FULLPHYSICS))
        mujoco.mj_getState(m, d, start, _FULLPHYSICS)
        states, rows = self._rollout.rollout(
            m, d, start[None], nstep=nstep, initial_warmstart=d.qacc_warmstart[None].copy()
        )
        for w in _BAD_WARNINGS:
            if d.warning[w].number:
                raise SimulationFailure(
                    f"MuJoCo {mujoco.mjtWarning(w).name} in the control period from "
                    f"t = {self.time:.3f} s (simulation unstable)"
                )
        if not np.all(np.isfinite(states)):
            raise SimulationFailure("non-finite MuJoCo state (simulation exploded)")
        return rows[0]

    def _add_substeps(self, rows: np.ndarray) -> None:
        """Turn S substeps' sensor rows (S, nsensordata) into labels (world frame) and add
        them to the period means: ground contacts grouped per polygon vertex, the tool's
        wrench about the CoM and its normal-force-weighted contact centroid. Contacts are
        summed in MuJoCo's contact order, as a per-substep loop over `data.contact` would."""
        p, n_sub = self.sensors, len(rows)
        ground = rows[:, p.ground].reshape(n_sub, GROUND_SLOTS, SLOT)
        block = rows[:, p.block].reshape(n_sub, -1, SLOT)
        slots = block.shape[1]
        n_ground, n_block = ground[:, 0, 0].astype(int), block[:, 0, 0].astype(int)
        if n_block.max() > slots:
            raise SimulationFailure(
                f"{n_block.max()} block contacts in one substep: more than the contact "
                f"sensor's {slots} slots (sims.backends.mujoco_flex.CONTACTS_PER_FACE_NODE)"
            )
        # MuJoCo lists geom–geom contacts before flex ones, so the block's first n_ground
        # contacts are the ground's; checked, since the labels rely on it.
        lead = np.arange(GROUND_SLOTS) < n_ground[:, None]
        if not np.array_equal(block[:, :GROUND_SLOTS, 4:7][lead], ground[:, :, 4:7][lead]):
            raise SimulationFailure("MuJoCo listed the block's ground contacts after others")
        sub, slot = np.nonzero(np.arange(slots) < n_block[:, None])  # in contact order
        c = block[sub, slot]
        on_ground = slot < n_ground[sub]
        force, normal_dir, tangent = c[:, 1:4], c[:, 7:10], c[:, 10:13]
        # The sensors' frames point away from the block: their force is the block's on the
        # other body; the force on the block is its opposite.
        f_world = -(
            force[:, 0:1] * normal_dir
            + force[:, 1:2] * tangent
            + force[:, 2:3] * cross3(normal_dir, tangent)
        )
        fx, fz, px, pz = f_world[:, 0], f_world[:, 2], c[:, 4], c[:, 6]
        normal = np.where(on_ground, 0.0, np.maximum(force[:, 0], 0.0))
        com = rows[:, p.block_pos]
        cx, cz = com[:, 0], com[:, 2]
        cos, sin = rows[:, p.block_xaxis][:, 0], rows[:, p.block_xaxis][:, 2]
        v, nv = self.spec.vertices, self.spec.num_vertices
        # Sums per substep are bincounts: they add in input order, i.e. contact order.
        g = np.flatnonzero(on_ground)
        sg = sub[g]
        dx = px[g, None] - (cx[sg, None] + cos[sg, None] * v[:, 0] - sin[sg, None] * v[:, 1])
        dz = pz[g, None] - (cz[sg, None] + sin[sg, None] * v[:, 0] + cos[sg, None] * v[:, 1])
        vertex = sg * nv + np.argmin(np.sqrt(dx * dx + dz * dz), axis=1)
        env = np.stack(
            [np.bincount(vertex, weights=f[g], minlength=n_sub * nv) for f in (fx, fz)], -1
        ).reshape(n_sub, nv, 2)
        t = np.flatnonzero(~on_ground)
        st = sub[t]
        tau = (px[t] - cx[st]) * fz[t] - (pz[t] - cz[st]) * fx[t]
        wrench = np.stack(
            [np.bincount(st, weights=w, minlength=n_sub) for w in (fx[t], fz[t], tau)], -1
        )
        weight = np.bincount(sub, weights=normal, minlength=n_sub)
        moment = np.stack(
            [np.bincount(sub, weights=normal * q, minlength=n_sub) for q in (px, pz)], -1
        )
        centroid = np.zeros((n_sub, 2))
        np.divide(moment, weight[:, None], out=centroid, where=weight[:, None] > 0)
        poses = np.stack([cx, cz, np.arctan2(sin, cos)], -1)
        control = rows[:, p.nodes].reshape(n_sub, -1, 3)
        nodes = p.weights @ control  # (S, n, 3)
        depth = penetration_depths(nodes, poses, v, self.spec.depth / 2)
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
