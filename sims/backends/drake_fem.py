"""Drake FEM backend (`sim.backend = "drake"`): the paper's own simulator.

Scene (world x along the table, z up, y depth; SI units):
- tool: tetrahedral FEM body on the mesh of `sims.tool.Tool` (written as a legacy .vtk),
  linear corotated material from the spec; the top-face vertices inside the grip are held by
  a fixed constraint to a gripper body.
- gripper: world → prismatic x → prismatic z → revolute about −y, so its joint positions
  are the planar ee pose (x, z, θ); PD joint actuators (implicit in SAP) are fed the
  commanded linear path (position and velocity) every substep; gravity off.
- block: rigid Convex prism on a PlanarJoint whose frames are rotated about x by +π/2
  (joint positions = CoM x, z, θ CCW in x–z), rigid hydroelastic so the tool can touch it;
  ground contact through small spheres at every polygon corner on both end faces (point
  contact), placed straight above each bottom vertex so a resting corner's contact point
  is the vertex itself. The prism's own hull is filtered against the ground.
- ground: a rigid slab with its top at z = 0 (Drake's deformable contact ignores
  half-spaces).

Labels (every substep, averaged with `sims.labels.PeriodMean`): ground forces from
`point_pair_contact_info` grouped per polygon vertex; tool wrench from
`deformable_contact_info(i).F_Ac_W` (spatial force on the tool at the contact mesh's
centroid C; negated for the block, its moment shifted to the CoM, its couple kept);
`tool_centroid` is the AREA centroid of the tool–block contact mesh (Drake does not expose
the pressures), weighted across substeps by the normal force.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from sims.backends.base import SimulationFailure, SingleWorldBackend, StepResult
from sims.config import GenerationConfig
from sims.labels import PeriodMean, group_by_vertex
from sims.scene import EpisodeSpec
from sims.tetmesh import write_vtk
from sims.timing import Stepping
from sims.tool import Tool, penetration_depth

_GRIPPER_MASS = 1.0
"""kg per gripper link: heavy against the ~3 g tool, so the PD loop tracks to µm."""


def _planar_pose_3d(pose: np.ndarray):
    """RigidTransform of a planar pose (x, z, θ): θ is a rotation about −y."""
    from pydrake.math import RigidTransform, RotationMatrix

    return RigidTransform(RotationMatrix.MakeYRotation(-pose[2]), [pose[0], 0.0, pose[1]])


def _corner_centres(vertices: np.ndarray, radius: float) -> np.ndarray:
    """Corner sphere centres (V, 2), block frame, `radius` from each vertex.

    Where "up" (+z of the block frame) points into the corner, the sphere sits straight above
    its vertex, so a resting corner's ground contact point is the vertex itself (no moment
    bias in the per-vertex labels); elsewhere it sits on the corner's bisector."""
    v = np.asarray(vertices, float)
    prev, nxt = np.roll(v, 1, 0), np.roll(v, -1, 0)
    a = (prev - v) / np.linalg.norm(prev - v, axis=1, keepdims=True)
    b = (nxt - v) / np.linalg.norm(nxt - v, axis=1, keepdims=True)
    bis = a + b
    bis /= np.linalg.norm(bis, axis=1, keepdims=True)
    up = np.array([0.0, 1.0])
    # Inward normals of the edges v→next and prev→v of a CCW polygon.
    n_next = np.stack([-b[:, 1], b[:, 0]], -1)
    n_prev = np.stack([a[:, 1], -a[:, 0]], -1)
    inside = (n_next @ up >= -1e-12) & (n_prev @ up >= -1e-12)
    direction = np.where(inside[:, None], up, bis)
    return v + radius * direction


class DrakeFemBackend(SingleWorldBackend):
    """One Drake world per episode; rebuilt on every `reset` (the block changes)."""

    name = "drake"
    _stepping: Stepping
    """The current episode's substeps (`spec.timing.stepping(sim.drake.dt)`), set at reset."""

    def __init__(self, cfg: GenerationConfig):
        super().__init__(cfg)
        self.opt = cfg.sim.drake
        self._tmp = tempfile.TemporaryDirectory(prefix="drc_drake_")
        self._mesh_cache: dict[tuple[float, int], Path] = {}

    # -- manifest -----------------------------------------------------------------------
    @staticmethod
    def versions() -> dict[str, str]:
        from importlib.metadata import PackageNotFoundError, version

        try:
            return {"drake": version("drake")}
        except PackageNotFoundError:
            import pydrake

            return {"drake": getattr(pydrake, "__version__", "unknown")}

    def settings(self) -> dict[str, object]:
        o = self.opt
        return {
            "dt": self.configured_stepping(self.opt.dt).dt,
            "contact_approximation": o.contact_approximation,
            "stiffness_damping": o.stiffness_damping,
            "tool_cells": self._cells(),
            "tets": 6 * self._cells() ** 3,
            "material": "linear_corotated",
            "corner_radius": o.corner_radius,
            "ground_stiffness": o.ground_stiffness,
            "dissipation": o.dissipation,
            "gripper_kp": o.gripper_kp,
            "tool_point": "area centroid of the tool-block contact mesh, normal-force weighted "
            "across substeps",
        }

    def close(self) -> None:
        self._tmp.cleanup()

    # -- building -----------------------------------------------------------------------
    def _cells(self) -> int:
        """Cells per edge of the config's tool as this backend meshes it."""
        return Tool.from_config(self.cfg.tool).simulated(self.opt).cells

    def _mesh_file(self, tool: Tool) -> Path:
        key = (tool.size, tool.cells)
        if key not in self._mesh_cache:
            name = f"tool_{tool.cells}_{tool.size:.6f}.vtk"
            self._mesh_cache[key] = write_vtk(tool.mesh, Path(self._tmp.name) / name)
        return self._mesh_cache[key]

    def _build(self, spec: EpisodeSpec) -> None:
        """One episode's diagram: plant and scene graph, the ground, the block on its planar
        joint, the PD gripper, the FEM tool held by it; then the context at the start pose."""
        from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
        from pydrake.systems.framework import DiagramBuilder

        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlant(
            MultibodyPlantConfig(
                time_step=self._stepping.dt,
                discrete_contact_approximation=self.opt.contact_approximation,
            ),
            builder,
        )
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -spec.gravity])
        ground_id = self._add_ground(plant, spec)
        block, planar, block_geom = self._add_block(plant, spec)
        gripper, grip_joints, grip_inst = self._add_gripper(plant)
        dm, tool_id, mesh = self._add_tool(plant, spec, gripper)
        plant.Finalize()
        self._planar, self._grip_joints, self._block_geom = planar, grip_joints, block_geom
        self._start(builder, plant, scene_graph, spec, ground_id, grip_inst)
        ref = dm.GetReferencePositions(tool_id).reshape(-1, 3)
        want = np.asarray(_planar_pose_3d(spec.ee_pose0).multiply(mesh.vertices.T).T)
        if ref.shape != want.shape or np.abs(ref - want).max() > 1e-9:
            raise SimulationFailure("Drake reordered or moved the tool mesh vertices")
        self._dm, self._tool_id = dm, tool_id
        self._block_index = block.index()
        self._tool_geom = dm.GetGeometryId(tool_id)
        self._surf_idx, self._surf_tris = mesh.surface_submesh()
        self._contact_port = plant.get_contact_results_output_port()
        self._mean = PeriodMean(spec.num_vertices)

    def _proximity(self, mu: float, stiffness: float | None = None, hint: float | None = None):
        """Proximity properties: Coulomb μ, Hunt–Crossley dissipation, optionally a point
        contact stiffness (N/m) and a rigid hydroelastic mesh of resolution `hint` (m)."""
        from pydrake.geometry import AddRigidHydroelasticProperties, ProximityProperties
        from pydrake.multibody.plant import CoulombFriction

        p = ProximityProperties()
        p.AddProperty("material", "coulomb_friction", CoulombFriction(mu, mu))
        p.AddProperty("material", "hunt_crossley_dissipation", self.opt.dissipation)
        if stiffness is not None:
            p.AddProperty("material", "point_contact_stiffness", stiffness)
        if hint is not None:
            AddRigidHydroelasticProperties(hint, p)
        return p

    def _add_ground(self, plant, spec: EpisodeSpec):
        """A slab with its top at z = 0 (Drake's deformable contact ignores half-spaces)."""
        from pydrake.geometry import Box as DBox
        from pydrake.math import RigidTransform

        o = self.opt
        gx_, gy_, gz_ = o.ground_size
        return plant.RegisterCollisionGeometry(
            plant.world_body(),
            RigidTransform([0.0, 0.0, -gz_ / 2]),
            DBox(gx_, gy_, gz_),
            "ground",
            self._proximity(spec.mu_ground, 2 * o.ground_stiffness, hint=o.ground_resolution_hint),
        )

    def _add_block(self, plant, spec: EpisodeSpec):
        """The block on a planar joint, its hull (for the tool) and corner spheres (for the
        ground); returns (body, joint, hull geometry id)."""
        from pydrake.geometry import Convex, Sphere
        from pydrake.math import RigidTransform, RotationMatrix
        from pydrake.multibody.tree import PlanarJoint, RotationalInertia, SpatialInertia

        o = self.opt
        world = plant.world_body()
        # Block on a planar joint: F rotated about x by +π/2 maps F's (x, y, z) to world
        # (x, z, −y), so the joint's (x, y, θ about F_z) are the world (x, z, θ about −y).
        block_inst = plant.AddModelInstance("block")
        inertia = np.asarray(spec.inertia, float)
        block = plant.AddRigidBody(
            "block",
            block_inst,
            SpatialInertia.MakeFromCentralInertia(
                spec.mass,
                np.zeros(3),
                RotationalInertia(
                    inertia[0, 0],
                    inertia[1, 1],
                    inertia[2, 2],
                    inertia[0, 1],
                    inertia[0, 2],
                    inertia[1, 2],
                ),
            ),
        )
        r_x = RigidTransform(RotationMatrix.MakeXRotation(np.pi / 2), np.zeros(3))
        f_frame = plant.AddFrame(_fixed_frame("block_F", world.body_frame(), r_x))
        m_frame = plant.AddFrame(_fixed_frame("block_M", block.body_frame(), r_x))
        planar = plant.AddJoint(PlanarJoint("block_planar", f_frame, m_frame))
        v2 = np.asarray(spec.vertices, float)
        h = spec.depth / 2
        pts = np.array([[x, y, z] for x, z in v2 for y in (-h, h)]).T
        block_geom = plant.RegisterCollisionGeometry(
            block,
            RigidTransform(),
            Convex(pts, "block"),
            "block",
            self._proximity(spec.mu_tool, hint=o.resolution_hint),
        )
        r = o.corner_radius
        for i, (cx, cz) in enumerate(_corner_centres(v2, r)):
            for side, y in (("front", -h + r), ("back", h - r)):
                plant.RegisterCollisionGeometry(
                    block,
                    RigidTransform([cx, y, cz]),
                    Sphere(r),
                    f"corner_{i}_{side}",
                    self._proximity(spec.mu_ground, 2 * o.ground_stiffness),
                )
        return block, planar, block_geom

    def _add_gripper(self, plant):
        """Prismatic x → prismatic z → revolute about −y (joint q = (x, z, θ)), PD actuated,
        gravity off; returns (end body, joints, model instance)."""
        from pydrake.multibody.tree import (
            PdControllerGains,
            PrismaticJoint,
            RevoluteJoint,
            SpatialInertia,
            UnitInertia,
        )

        o = self.opt
        world = plant.world_body()
        grip_inst = plant.AddModelInstance("gripper")
        link_inertia = SpatialInertia(_GRIPPER_MASS, np.zeros(3), UnitInertia.SolidCube(0.05))
        gx = plant.AddRigidBody("gripper_x", grip_inst, link_inertia)
        gz = plant.AddRigidBody("gripper_z", grip_inst, link_inertia)
        gripper = plant.AddRigidBody("gripper", grip_inst, link_inertia)
        jx = plant.AddJoint(
            PrismaticJoint("grip_x", world.body_frame(), gx.body_frame(), [1.0, 0.0, 0.0])
        )
        jz = plant.AddJoint(
            PrismaticJoint("grip_z", gx.body_frame(), gz.body_frame(), [0.0, 0.0, 1.0])
        )
        jt = plant.AddJoint(
            RevoluteJoint("grip_theta", gz.body_frame(), gripper.body_frame(), [0.0, -1.0, 0.0])
        )
        for joint, kp in ((jx, o.gripper_kp), (jz, o.gripper_kp), (jt, o.gripper_kp * 1e-2)):
            act = plant.AddJointActuator(f"{joint.name()}_act", joint)
            kd = 2.0 * np.sqrt(kp * 3 * _GRIPPER_MASS)
            act.set_controller_gains(PdControllerGains(p=kp, d=kd))
        plant.set_gravity_enabled(grip_inst, False)
        return gripper, (jx, jz, jt), grip_inst

    def _add_tool(self, plant, spec: EpisodeSpec, gripper):
        """The FEM tool at the initial gripper pose, its grip fixed to the gripper body;
        returns (deformable model, body id, mesh)."""
        from pydrake.geometry import Box as DBox
        from pydrake.geometry import GeometryInstance, Mesh
        from pydrake.math import RigidTransform
        from pydrake.multibody.fem import DeformableBodyConfig, MaterialModel

        tool = spec.tool.simulated(self.opt)  # at sim.drake.tool_cells where set
        mesh, path = tool.mesh, self._mesh_file(tool)
        cfg = DeformableBodyConfig()
        cfg.set_youngs_modulus(tool.youngs_modulus)
        cfg.set_poissons_ratio(tool.poissons_ratio)
        cfg.set_mass_density(tool.density)
        cfg.set_material_model(MaterialModel.kLinearCorotated)
        cfg.set_stiffness_damping_coefficient(self.opt.stiffness_damping)
        # The .vtk mesh is in the gripper frame; placed at the initial gripper pose.
        geom = GeometryInstance(_planar_pose_3d(spec.ee_pose0), Mesh(str(path)), "tool")
        geom.set_proximity_properties(self._proximity(spec.mu_tool))
        dm = plant.mutable_deformable_model()
        tool_id = dm.RegisterDeformableBody(geom, cfg, tool.size / tool.cells)
        # The grip: every top-face vertex inside the held square (a thin slab around z = 0).
        slab = 1e-3 * tool.size
        pin_half = tool.grip_half_width + slab
        dm.AddFixedConstraint(
            tool_id,
            gripper,
            RigidTransform(),
            DBox(2 * pin_half, 2 * pin_half, 2 * slab),
            RigidTransform(),
        )
        return dm, tool_id, mesh

    def _start(self, builder, plant, scene_graph, spec, ground_id, grip_inst) -> None:
        """Filter the block's hull against the ground, build the diagram and put block and
        gripper at their start poses, the gripper's target fixed there."""
        from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
        from pydrake.systems.analysis import Simulator

        # The block's convex hull must not touch the ground: its corners' spheres do.
        scene_graph.collision_filter_manager().Apply(
            CollisionFilterDeclaration().ExcludeBetween(
                GeometrySet(self._block_geom), GeometrySet(ground_id)
            )
        )
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        plant_context = plant.GetMyMutableContextFromRoot(context)
        jx, jz, jt = self._grip_joints
        self._planar.set_pose(plant_context, spec.block_pose0[:2], spec.block_pose0[2])
        jx.set_translation(plant_context, spec.ee_pose0[0])
        jz.set_translation(plant_context, spec.ee_pose0[1])
        jt.set_angle(plant_context, spec.ee_pose0[2])
        plant.get_actuation_input_port().FixValue(plant_context, np.zeros(plant.num_actuators()))
        self._desired_port = plant.get_desired_state_input_port(grip_inst)
        self._desired_port.FixValue(plant_context, np.r_[spec.ee_pose0, np.zeros(3)])
        simulator = Simulator(diagram, context)
        simulator.Initialize()
        self._plant, self._scene_graph, self._diagram = plant, scene_graph, diagram
        self._context, self._plant_context, self._simulator = context, plant_context, simulator

    # -- stepping -----------------------------------------------------------------------
    def _advance(self, start: np.ndarray, delta: np.ndarray, n: int) -> None:
        """n substeps with the gripper target moving linearly from `start` by `delta`."""
        dt = self._stepping.dt
        vel = delta / (n * dt) if n else np.zeros(3)
        sim = self._simulator
        for k in range(n):
            target = start + delta * (k + 1) / n
            self._desired_port.FixValue(self._plant_context, np.r_[target, vel])
            sim.AdvanceTo(self._context.get_time() + dt)
            self._accumulate()

    def _accumulate(self) -> None:
        spec = self._spec
        pc = self._plant_context
        results = self._contact_port.Eval(pc)
        q = self._planar
        pose = np.r_[q.get_translation(pc), q.get_rotation(pc)]
        com = np.array([pose[0], 0.0, pose[1]])

        pts, fs, depth = [], [], 0.0
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            if info.bodyB_index() == self._block_index:
                f = np.asarray(info.contact_force())
            elif info.bodyA_index() == self._block_index:
                f = -np.asarray(info.contact_force())
            else:
                continue
            p = np.asarray(info.contact_point())
            pts.append([p[0], p[2]])
            fs.append([f[0], f[2]])
            depth = max(depth, info.point_pair().depth)
        verts = spec.vertices_world(pose)
        env, _ = group_by_vertex(np.reshape(pts, (-1, 2)), np.reshape(fs, (-1, 2)), verts)

        wrench = np.zeros(3)
        centroid, weight = np.zeros(2), 0.0
        for i in range(results.num_deformable_contacts()):
            info = results.deformable_contact_info(i)
            if {info.id_A(), info.id_B()} != {self._tool_geom, self._block_geom}:
                continue
            F = info.F_Ac_W()
            sign = -1.0 if info.id_A() == self._tool_geom else 1.0
            f = sign * np.asarray(F.translational())
            tau = sign * np.asarray(F.rotational())
            mesh = info.contact_mesh()
            c = np.asarray(mesh.centroid())
            m_com = tau + np.cross(c - com, f)
            # Planar moment (CCW in x–z) is the moment about −y.
            wrench += np.array([f[0], f[2], -m_com[1]])
            normal = sum(mesh.area(j) * mesh.face_normal(j) for j in range(mesh.num_faces()))
            normal_force = abs(float(f @ normal)) / max(float(np.linalg.norm(normal)), 1e-300)
            centroid += normal_force * c[[0, 2]]
            weight += normal_force
        depth = penetration_depth(self._tool_positions(), verts, spec.depth / 2)
        self._mean.add(env, wrench, centroid / weight if weight > 0 else None, weight, depth)

    def _tool_positions(self) -> np.ndarray:
        return np.asarray(self._dm.GetPositions(self._plant_context, self._tool_id)).T

    def _state(self, t: float) -> StepResult:
        pc = self._plant_context
        q = self._planar
        pose = np.r_[q.get_translation(pc), q.get_rotation(pc)]
        vel = np.r_[q.get_translational_velocity(pc), q.get_angular_velocity(pc)]
        ee = np.array(
            [
                self._grip_joints[0].get_translation(pc),
                self._grip_joints[1].get_translation(pc),
                self._grip_joints[2].get_angle(pc),
            ]
        )
        surf = self._tool_positions()[self._surf_idx]
        if not (
            np.all(np.isfinite(pose)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(surf))
        ):
            raise SimulationFailure("non-finite state (diverging step)")
        m = self._mean.result()
        self._mean.reset()
        return StepResult(
            time=t,
            ee_pose=ee,
            block_pose=pose,
            block_velocity=vel,
            tool_surface_vertices=surf,
            tool_surface_triangles=self._surf_tris,
            **m,
        )

    def _reset_one(self, spec: EpisodeSpec) -> StepResult:
        self._spec = spec
        self._stepping = st = spec.timing.stepping(self.opt.dt)
        self._build(spec)
        self._target = np.asarray(spec.ee_pose0, float).copy()
        n_settle, n_period = st.settle_substeps, st.substeps
        # Settle with the gripper held; step 0's forces are means over the last period.
        self._run(self._target, np.zeros(3), max(n_settle - n_period, 0))
        self._mean.reset()
        self._run(self._target, np.zeros(3), min(n_settle, n_period))
        self._t = 0.0
        return self._state(0.0)

    def _run(self, start: np.ndarray, delta: np.ndarray, n: int) -> None:
        try:
            self._advance(start, delta, n)
        except SimulationFailure:
            raise
        except RuntimeError as err:
            raise SimulationFailure(f"Drake solver failure: {err}") from err

    def _step_one(self, action: np.ndarray) -> StepResult:
        st = self._stepping
        start = self._target.copy()
        self._target = start + action
        self._run(start, action, st.substeps)
        self._t += st.control_period
        return self._state(self._t)


def _fixed_frame(name: str, parent, X):
    from pydrake.multibody.tree import FixedOffsetFrame

    return FixedOffsetFrame(name, parent, X)
