"""The Warp backend (`sim.backend = "warp"`): Newton's VBD solver with the tool as a
tetrahedral FEM soft body, many episodes advanced together as independent worlds of one model.

Scene per world (world frame, SI): ground plane z = 0; the block as a rigid prism (a convex
mesh of the polygon extruded over y ∈ [−depth/2, depth/2]) held in the x–z plane by a D6
joint to the world whose free axes are x, z translation and rotation about y. A joint rather
than a per-substep projection: the constraint is part of VBD's implicit solve, so it adds no
energy, and its reactions act out of the plane only (y force, x/z moments), so they do not
enter the planar labels. The tool is the mesh of `sims.tool.Tool` (`add_soft_mesh`, its
masses overwritten with the tool's lumped node masses), stable neo-Hookean with the Lamé
parameters of E, ν and VBD's damping of the tool's damping time (`vbd_damping`). The held
particles (the top-face nodes inside the grip) are heavy (`HELD_PARTICLE_MASS`): before every
substep a Warp kernel puts them where the gripper's linear path starts the substep, with the
velocity that takes VBD's own integration of them to where it ends, so the solver sees the
grip move within its step.

Contact forces come from the solver (`SolverVBD` CONTACT_F observables, evaluated at each
substep's final iterate) and are reduced per world on the device: ground forces summed onto
the nearest polygon vertex, the tool wrench about the CoM, and the normal-force-weighted tool
contact centroid, summed over a control period. Only small per-world arrays and the tool
surface vertices come back to the host per control step.

Friction: Newton mixes μ as the geometric mean of the two sides. The block carries two
copies of its shape: one that collides with the ground only (μ_ground, the ground plane of
its world also has μ_ground) and one that collides with tool particles only (μ_tool, as the
model's particle μ), so both pairs get exactly the scene's μ. VBD smooths Coulomb friction
below `sim.warp.friction_epsilon` of slip speed (Newton's default, 1e-2 m/s; at 1e-3 the
10-iteration solve no longer closed the force balance).

A world whose state turns non-finite or runs away fails alone: it is reported once with its
reason and then frozen (held still) with any world that has finished; the others go on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import newton
import numpy as np
import warp as wp

from sims.backends import _warp_kernels as K
from sims.backends.device_batch import DeviceBackend, DeviceBatch, PackedRow, allocate_worlds
from sims.config import GenerationConfig
from sims.scene import EpisodeSpec, shape_polygon
from sims.tool import Tool, gripper_to_world

wp.config.quiet = True

FAILURE_REASONS = {
    K.FAIL_NONFINITE: "warp: non-finite tool or block state (solver diverged)",
    K.FAIL_TOOL_STRETCH: "warp: tool mesh blew up (a particle left the tool's reach)",
    K.FAIL_BLOCK_RUNAWAY: "warp: block speed ran away (solver diverged)",
}
_BLOCK_RUNAWAY_SPEED = 20.0  # m/s; a diverged solve, not a fast push (the driver rejects > 2)
HELD_PARTICLE_MASS = 10.0
"""kg per held tool particle. Not 0 (kinematic): VBD does not move a massless particle within
its step, so its damping never saw the grip move and the viscous force of a press was a
tenth of Kelvin–Voigt's; heavy particles given the grip's velocity are integrated by VBD
onto the path (`_warp_kernels.drive_particles`), and the ~3 g tool's elastic forces
(< 1 N) move them < 1 µm off it in a 2 ms substep."""


def lame(youngs: float, poisson: float) -> tuple[float, float]:
    """Lamé μ, λ (Pa) of Young's modulus (Pa) and Poisson's ratio."""
    return youngs / (2 * (1 + poisson)), youngs * poisson / ((1 + poisson) * (1 - 2 * poisson))


VBD_ITERATIONS_AT_3_CELLS = 80
"""VBD iterations per 2 ms substep that converge the 3-cell tool: tilted 36° it rests
0.086 mm / 0.074° off (60: 0.099 / 0.089, on the edge; 30: 0.19 / 0.19), the reference Drake
0.079 / 0.068 (bench/press.py)."""


VBD_ITERATIONS_EXPONENT = float(np.log2(4.5))
"""How VBD's iteration count grows above 3 cells per edge, (cells/3)^p: Gauss–Seidel's count
for the slowest (whole body) mode grows at least as the square of the nodes along an edge,
and the tilted hanging test at 6 cells needs 4.5× the 3-cell count, not 4×: rest
0.1004 / 0.0963 / 0.0936 mm at 320 / 360 / 400 iterations (Drake 0.089; the rule 0.1 mm), so
p = log2(4.5) ≈ 2.17 puts 360 there."""


def vbd_iterations(cells: int) -> int:
    """VBD iterations per substep for a tool of `cells` hex cells per edge: the larger of
    VBD_ITERATIONS_AT_3_CELLS · (cells/3)² (the square rule; 36 at 2 cells) and
    VBD_ITERATIONS_AT_3_CELLS · (cells/3)^VBD_ITERATIONS_EXPONENT (measured above 3 cells) — 80
    at 3 cells, 360 at 6, where the tilted tool rests 0.096 mm / 0.086° off
    (bench/results/press_warp.json)."""
    square = int(np.ceil(VBD_ITERATIONS_AT_3_CELLS * (cells / 3) ** 2))
    measured = round(VBD_ITERATIONS_AT_3_CELLS * (cells / 3) ** VBD_ITERATIONS_EXPONENT)
    return max(square, measured)


def vbd_damping(damping_time: float, youngs: float) -> float:
    """Pa·s: VBD's tetrahedral damping coefficient d of a Kelvin–Voigt damping time β (s).

    Newton's VBD damps the rate of C = FᵀF: its stress is 2d·F·Ċ, 4d·ε̇ at small strain, one
    coefficient for every strain component. Drake's stiffness damping and MuJoCo's flex
    damping are β times the elastic stiffness, so a press (uniaxial stress) sees β·E·ε̇;
    d = β·E/4 gives VBD the same (its shear damping is then (1 + ν) = 1.1× theirs, its bulk
    damping 0.8×; `sims.press.run_dynamic_press` measures the press)."""
    return damping_time * youngs / 4.0


def prism_mesh(vertices: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle mesh (2V, 3), (4V − 4, 3) of a convex polygon (V, 2) in x–z extruded over
    y ∈ [−depth/2, depth/2], body frame, outward faces."""
    v = len(vertices)
    y = depth / 2
    pts = np.concatenate(
        [
            np.c_[vertices[:, 0], np.full(v, -y), vertices[:, 1]],
            np.c_[vertices[:, 0], np.full(v, y), vertices[:, 1]],
        ]
    )
    tris = []
    for i in range(1, v - 1):
        tris += [[0, i, i + 1], [v, v + i + 1, v + i]]
    for i in range(v):
        j = (i + 1) % v
        tris += [[i, j, v + j], [i, v + j, v + i]]
    tris = np.asarray(tris)
    centre = pts.mean(0)
    a, b, c = (pts[tris[:, k]] for k in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), (a + b + c) / 3 - centre) < 0
    tris[inward] = tris[inward][:, [0, 2, 1]]
    return pts, tris


def _quat_planar(theta: float) -> wp.quat:
    """3D rotation of planar angle θ (counter-clockwise in x–z = −θ about +y)."""
    return wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), -float(theta))


@dataclass
class _Tool:
    """The tool template: mesh in the gripper frame, pinned particles, colouring."""

    local: np.ndarray  # (n, 3) rest positions, gripper frame
    tets: np.ndarray
    pinned: np.ndarray  # (n,) bool
    surface_index: np.ndarray  # (s,) particle indices of the surface
    surface_tris: np.ndarray  # (k, 3) into surface_index
    colors: list[np.ndarray]
    mass: float  # kg, before the pinned particles are made kinematic
    builder: Any


def _cache_marker(device: str, worlds: int) -> Path:
    """A file in Warp's kernel cache saying this device kind and batch size ran before.

    Warp compiles a module once per thread-block size, and on CUDA Newton picks block sizes
    from the number of bodies, so a new batch size can compile kernels again."""
    root = Path(wp.config.kernel_cache_dir or Path.home() / ".cache" / "warp")
    kind = "cuda" if device.startswith("cuda") else "cpu"
    size = f"-{worlds}" if kind == "cuda" else ""
    return root / f"drc-warp-ready-{wp.__version__}-{newton.__version__}-{kind}{size}"


class WarpFemBackend(DeviceBackend):
    """Newton VBD soft-tool scene; `max_worlds` = `sim.warp.worlds` episodes per batch."""

    name = "warp"

    def __init__(self, cfg: GenerationConfig):
        self.opts = cfg.sim.warp
        super().__init__(cfg)
        self._tools: dict[Tool, _Tool] = {}

    def iterations(self, cells: int) -> int:
        """VBD iterations per substep for a tool of `cells`: sim.warp.iterations, or where
        that is None the per-mesh count (`vbd_iterations`)."""
        o = self.opts
        return int(o.iterations) if o.iterations is not None else vbd_iterations(cells)

    def cache_marker(self, worlds: int) -> Path:
        return _cache_marker(self.device, worlds)

    @staticmethod
    def versions() -> dict[str, str]:
        return {"warp-lang": wp.__version__, "newton": newton.__version__}

    def settings(self) -> dict[str, object]:
        o = self.opts
        return {
            "solver": "SolverVBD",
            "device": self.device,
            **o.model_dump(),
            "iterations_used": self.iterations(self.cfg.tool.cells),
            "material": "stable neo-Hookean (Lamé μ, λ of E, ν)",
            "tets_per_cell": 6,
            "plane_constraint": "D6 joint (free: x, z, rotation about y)",
        }

    # ------------------------------------------------------------------ building
    def _tool(self, spec: EpisodeSpec) -> _Tool:
        o = self.opts
        desc = spec.tool.simulated(o)  # E and ν as this backend's options make them
        if desc in self._tools:
            return self._tools[desc]
        mesh = desc.mesh
        mu, lam = lame(desc.youngs_modulus, desc.poissons_ratio)
        # No gravity of its own: the template serves episodes of any gravity (the key is the
        # tool alone); `_template_world` sets its world's after merging it.
        tb = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        tb.add_soft_mesh(
            pos=(0.0, 0.0, 0.0),
            rot=wp.quat_identity(),
            scale=1.0,
            vel=(0.0, 0.0, 0.0),
            vertices=mesh.vertices.tolist(),
            indices=mesh.tets.ravel().tolist(),
            density=desc.density,
            k_mu=mu,
            k_lambda=lam,
            k_damp=vbd_damping(o.stiffness_damping, desc.youngs_modulus),
            particle_radius=o.particle_radius,
        )
        # The one lumping of `sims.tool` (add_soft_mesh lumps a quarter of each tetrahedron
        # per vertex, which the 6-tet split makes asymmetric); held particles are driven.
        mass = float(desc.node_mass.sum())
        top = desc.held
        for i, m in enumerate(desc.node_mass):
            tb.particle_mass[i] = HELD_PARTICLE_MASS if top[i] else float(m)
        tb.color()
        tool = _Tool(
            mesh.vertices.copy(),
            mesh.tets,
            top,
            desc.surface_nodes,
            desc.surface_triangles,
            [np.asarray(g, int) for g in tb.particle_color_groups],
            mass,
            tb,
        )
        self._tools[desc] = tool
        return tool

    def label_kernel_seconds(self, periods: int) -> dict[str, float]:
        """Wall seconds per control period of the current batch with the device label
        kernels in the captured graph ("with") and without ("without"): their cost, for
        benchmarks. The batch's state advances by 2·(periods + 1) periods."""
        b = self._b
        if b is None:
            raise RuntimeError("label_kernel_seconds() before reset()")
        out = {}
        saved = b.graph
        for key, flag in (("with", True), ("without", False)):
            b.label_kernels = flag
            b.graph = None
            b._run(b.nsub)  # captures the graph
            wp.synchronize_device(b.device)
            t = time.perf_counter()
            for _ in range(periods):
                b._run(b.nsub)
            wp.synchronize_device(b.device)
            out[key] = (time.perf_counter() - t) / periods
        b.label_kernels = True
        b.graph = saved
        return out


class _Batch(DeviceBatch):
    """One Newton model of B worlds on the device: its solver, collision pipeline, states and
    the label kernels of each substep; the worlds' shared arrays are `w` (`WorldArrays`)."""

    failure_reasons = FAILURE_REASONS
    failure_prefix = "warp"

    def __init__(self, owner: WarpFemBackend, specs: list[EpisodeSpec]):
        super().__init__(owner, specs, owner.opts.dt, owner.opts.graph_capture)
        self.opts = owner.opts
        tools = [owner._tool(s) for s in specs]
        tool = tools[0]
        if any(t is not tool for t in tools):
            raise ValueError("all episodes of a batch need the same tool")
        if any(abs(s.mu_tool - specs[0].mu_tool) > 1e-12 for s in specs):
            raise ValueError("all episodes of a batch need the same tool friction")
        self.tools = tools
        n_p = len(tool.local)
        self.p_start = np.arange(self.B + 1) * n_p
        self.world_body = np.arange(self.B, dtype=np.int32)
        local = np.tile(tool.local, (self.B, 1)).astype(np.float32)
        self.model = self._model(specs, tool, local)
        self._solver(owner.iterations(specs[0].tool.cells))
        self.w = allocate_worlds(specs, tool.surface_index, PackedRow.WIDTH, self.device)
        self.surface_tris = tool.surface_tris
        self._surface_q = self.s0.particle_q.reshape((self.B, n_p))
        self._tool_arrays(tool, local)
        self.last = np.array([s.block_pose0 for s in specs], float)  # last finite block pose
        self.label_kernels = True

    # ------------------------------------------------------------------ building
    def _model(self, specs: list[EpisodeSpec], tool: _Tool, local: np.ndarray) -> Any:
        """The finalized model: B worlds, each tool's particles at its gripper's start pose
        (`local` (B·n, 3) float32, the tool's rest positions in the gripper frame)."""
        o, B = self.opts, self.B
        b = _replicated_builder(self.owner, specs, tool)
        # One colouring per tool, repeated per world: each world's Gauss–Seidel order is the
        # same whatever the batch, so an episode gives the same result alone or batched.
        offsets = self.p_start[:-1, None]
        b.set_coloring([(offsets + g[None, :]).ravel() for g in tool.colors])
        b.body_color_groups = [np.arange(B, dtype=int)]
        pworld = np.repeat(np.arange(B), len(tool.local))
        ee0 = np.stack([s.ee_pose0 for s in specs])
        q0 = gripper_to_world(ee0[pworld], local)
        model = b.finalize(device=self.device)
        model.particle_q.assign(q0.astype(np.float32))
        model.soft_contact_ke = o.tool_contact_stiffness
        model.soft_contact_kd = o.tool_contact_damping
        model.soft_contact_mu = specs[0].mu_tool
        return model

    def _solver(self, iterations: int) -> None:
        """The collision pipeline, VBD (`iterations` per substep) with its contact-force
        observables, states, control."""
        o, model = self.opts, self.model
        self.pipe = newton.CollisionPipeline(model, soft_contact_gap=o.soft_contact_gap)
        self.contacts = self.pipe.contacts()
        self.solver = newton.solvers.SolverVBD(
            model,
            iterations=iterations,
            friction_epsilon=o.friction_epsilon,
        )
        self.obs = self.solver.observables(
            {self.solver.ObservableKind.CONTACT_F}, contacts=self.contacts
        )
        self.s0, self.s1 = model.state(), model.state()
        self.control = model.control()
        # No joint forces act on the free blocks; without `joint_f` VBD skips its joint-force
        # launch, whose module (XPBD's kernels, ~27 s to compile on a CPU) then never builds.
        self.control.joint_f = None

    def _tool_arrays(self, tool: _Tool, local: np.ndarray) -> None:
        """Newton's own per-world and per-particle device arrays beside `w`, and what the
        contact reductions read of the model and solver (`contact_shapes`)."""
        B, dev = self.B, self.device
        roles = np.tile(np.array([1, 2, 3], np.int32), B)  # ground, block↔ground, block↔tool
        self.shape_role = wp.array(roles, dtype=wp.int32, device=dev)
        self.world_body_d = wp.array(self.world_body, dtype=wp.int32, device=dev)
        self.local = wp.array(local, dtype=wp.vec3, device=dev)
        pinned = np.tile(tool.pinned, B).astype(np.int32)
        self.pinned = wp.array(pinned, dtype=wp.int32, device=dev)
        self.frozen_q = wp.zeros(self.model.particle_count, dtype=wp.vec3, device=dev)
        self.frozen_body_q = wp.zeros(B, dtype=wp.transform, device=dev)
        self.counter = wp.zeros(2, dtype=wp.int32, device=dev)
        """[substep k of the period, substeps in the period] for the gripper's path."""
        shapes = K.ContactShapes()
        shapes.contact_f = self.obs.contact_f
        shapes.shape_role = self.shape_role
        shapes.shape_world = self.model.shape_world
        shapes.shape_body = self.model.shape_body
        shapes.body_q = self.s1.body_q
        self.contact_shapes = shapes

    # ------------------------------------------------------------------ stepping
    def _substep(self) -> None:
        """One solver substep of every world; the new state is copied back into `s0`."""
        m, s0, s1, dev = self.model, self.s0, self.s1, self.device
        self._launch(
            K.drive_particles,
            m.particle_count,
            m.particle_world,
            self.pinned,
            self.local,
            self.frozen_q,
            self.counter,
            m.gravity,
            self.dt,
            outputs=[s0.particle_q, s0.particle_qd],
        )
        self._launch(
            K.freeze_bodies,
            self.B,
            self.world_body_d,
            self.frozen_body_q,
            outputs=[s0.body_q, s0.body_qd],
        )
        s0.clear_forces()
        self.pipe.collide(s0, self.contacts)
        self.solver.step(s0, s1, self.control, self.contacts, self.dt, observables=self.obs)
        if self.label_kernels:  # off only to time the solver alone (label_kernel_seconds)
            self._label_kernels(s1)
        for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
            wp.copy(getattr(s0, name), getattr(s1, name))
        wp.launch(K.advance_substep, 1, inputs=[self.counter], device=dev)

    def _label_kernels(self, s1: Any) -> None:
        """Reduce this substep's solver contact forces per world; check for divergence."""
        m, c = self.model, self.contacts
        shapes = self.contact_shapes
        self._launch(
            K.accumulate_rigid_contacts,
            c.rigid_contact_max,
            shapes,
            c.rigid_contact_count,
            c.rigid_contact_shape0,
            c.rigid_contact_shape1,
            c.rigid_contact_point0,
            c.rigid_contact_point1,
        )
        if c.soft_contact_max > 0:
            self._launch(
                K.accumulate_soft_contacts,
                c.soft_contact_max,
                shapes,
                c.soft_contact_count,
                c.rigid_contact_max,
                c.soft_contact_shape,
                c.soft_contact_body_pos,
                c.soft_contact_normal,
            )
        self._launch(
            K.check_particles,
            m.particle_count,
            s1.particle_q,
            m.particle_world,
            self.local,
            self.world_body_d,
            s1.body_q,
            self.opts.max_tool_stretch,
        )
        self._launch(
            K.check_blocks, self.B, self.world_body_d, s1.body_q, s1.body_qd, _BLOCK_RUNAWAY_SPEED
        )

    def _start_substeps(self, nsub: int) -> None:
        self.counter.assign(np.array([0, max(nsub, 1)], np.int32))

    def _pack(self) -> None:
        self._launch(K.pack_results, self.B, self.world_body_d, self.s0.body_q, self.s0.body_qd)

    def _surface_positions(self) -> Any:
        return self._surface_q

    def _hold(self, mask: np.ndarray) -> None:
        """A finite snapshot of the worlds in `mask`, where they are held from now on."""
        q = self.s0.particle_q.numpy()
        bq = self.s0.body_q.numpy()
        local = self.local.numpy().astype(float)
        fq = self.frozen_q.numpy()
        fb = self.frozen_body_q.numpy()
        for w in np.flatnonzero(mask):
            sl = slice(self.p_start[w], self.p_start[w + 1])
            qw = q[sl]
            if not np.all(np.isfinite(qw)):
                qw = gripper_to_world(self.pose[w], local[sl])
            fq[sl] = qw
            b = self.world_body[w]
            if np.all(np.isfinite(bq[b])):
                fb[w] = bq[b]
            else:
                pose = self.last[w]
                t = wp.transform(wp.vec3(pose[0], 0.0, pose[1]), _quat_planar(pose[2]))
                fb[w] = np.asarray(t)
        self.frozen_q.assign(fq)
        self.frozen_body_q.assign(fb)

    def _on_rows(self, out: np.ndarray, valid: np.ndarray) -> None:
        pose = out[:, PackedRow.POSE]
        finite = np.all(np.isfinite(pose), axis=1) & valid
        self.last[finite] = pose[finite]  # the pose a frozen diverged world is held at


WarpFemBackend.batch_cls = _Batch

_UNIT_PARAMS = {
    "rectangle": {"width": 1.0, "height": 1.0},
    "triangle": {"width": 1.0, "height": 1.0},
    "pentagon": {"side": 1.0},
}
_CANONICAL: dict[str, Any] = {}


def _canonical_mesh(shape: str) -> Any:
    """Unit prism (depth 1, y ∈ [−½, ½]) of a shape class, shared by every world."""
    if shape not in _CANONICAL:
        pts, tris = prism_mesh(shape_polygon(shape, _UNIT_PARAMS[shape]), 1.0)
        _CANONICAL[shape] = newton.Mesh(
            pts.astype(np.float32), tris.ravel().astype(np.int32), compute_inertia=False
        )
    return _CANONICAL[shape]


def _block_geometry(spec: EpisodeSpec) -> tuple[Any, tuple[float, float, float], np.ndarray]:
    """(mesh, scale, offset (x, z)) with mesh·scale + offset = the block's prism, body frame.

    Known shape classes share one unit mesh scaled per world (every face of these prisms
    is parallel or perpendicular to y, and the tool meets faces parallel to y, where the
    scaled closest-point query is exact); any other polygon gets its own mesh."""
    if spec.shape in _UNIT_PARAMS:
        unit = shape_polygon(spec.shape, _UNIT_PARAMS[spec.shape])
        p = spec.shape_params
        sx, sz = (p["side"], p["side"]) if spec.shape == "pentagon" else (p["width"], p["height"])
        off = spec.vertices[0] - unit[0] * (sx, sz)
        if np.allclose(unit * (sx, sz) + off, spec.vertices, atol=1e-12):
            return _canonical_mesh(spec.shape), (sx, spec.depth, sz), off
    pts, tris = prism_mesh(spec.vertices, spec.depth)
    mesh = newton.Mesh(pts.astype(np.float32), tris.ravel().astype(np.int32), compute_inertia=False)
    return mesh, (1.0, 1.0, 1.0), np.zeros(2)


def _hull_radius(mesh: Any, scale: tuple[float, float, float]) -> float:
    """Broad-phase radius of a scaled convex mesh, as Newton computes it when a shape is added
    (half the diagonal of its local bounding box)."""
    v = np.asarray(mesh.vertices, float) * np.asarray(scale, float)
    return float(0.5 * np.linalg.norm(v.max(0) - v.min(0)))


def _template_world(owner: WarpFemBackend, s0: EpisodeSpec, tool: _Tool) -> Any:
    """One world: ground, the block (a unit-rectangle placeholder, replaced per world) with
    one shape that meets the ground and one that meets the tool, its plane joint, the tool."""
    o = owner.opts
    JD = newton.ModelBuilder.JointDofConfig
    t = newton.ModelBuilder(gravity=(0.0, 0.0, -s0.gravity))
    t.rigid_gap = o.contact_gap
    t.add_ground_plane(
        cfg=newton.ModelBuilder.ShapeConfig(
            mu=s0.mu_ground, ke=o.contact_stiffness, kd=o.contact_damping, gap=o.contact_gap
        )
    )
    body = t.add_link(
        mass=1.0, inertia=wp.mat33(np.eye(3)), com=wp.vec3(0.0, 0.0, 0.0), lock_inertia=True
    )
    mesh = _canonical_mesh("rectangle")
    block_sides = (
        (
            {"mu": s0.mu_ground, "ke": o.contact_stiffness, "kd": o.contact_damping},
            {"has_particle_collision": False},
        ),
        (
            {"mu": s0.mu_tool, "ke": o.tool_contact_stiffness, "kd": o.tool_contact_damping},
            {"has_shape_collision": False, "has_particle_collision": True},
        ),
    )
    for contact, collides in block_sides:
        shape = newton.ModelBuilder.ShapeConfig(
            **contact, density=0.0, gap=o.contact_gap, **collides
        )
        t.add_shape_convex_hull(body, mesh=mesh, cfg=shape)
    j = t.add_joint_d6(
        -1,
        body,
        linear_axes=[JD(axis=(1, 0, 0)), JD(axis=(0, 0, 1))],
        angular_axes=[JD(axis=(0, 1, 0))],
    )
    t.add_articulation([j])
    t.add_builder(tool.builder)
    t.gravity = (0.0, 0.0, -s0.gravity)  # add_builder adopted the tool template's
    if (t.shape_count, t.body_count, t.joint_count) != (3, 1, 1):
        raise RuntimeError("unexpected template world layout")
    return t


def _replicated_builder(owner: WarpFemBackend, specs: list[EpisodeSpec], tool: _Tool) -> Any:
    """The template world replicated len(specs) times, then each world's block, friction
    and start pose written into its copy."""
    s0 = specs[0]
    b = newton.ModelBuilder(gravity=(0.0, 0.0, -s0.gravity))
    b.rigid_gap = owner.opts.contact_gap
    b.replicate(_template_world(owner, s0, tool), len(specs))
    for w, spec in enumerate(specs):
        _place_world(b, w, spec)
        if spec.gravity != s0.gravity:
            b.world_gravity[w] = wp.vec3(0.0, 0.0, -spec.gravity)
    return b


def _place_world(b: Any, w: int, spec: EpisodeSpec) -> None:
    """World w's block (pose, mass, inertia, shape) and frictions in the replicated builder;
    per world, body w and shapes 3w (ground), 3w + 1 (block↔ground), 3w + 2 (block↔tool)."""
    x0 = wp.transform(
        wp.vec3(spec.block_pose0[0], 0.0, spec.block_pose0[1]),
        _quat_planar(spec.block_pose0[2]),
    )
    inertia = np.asarray(spec.inertia, float)
    b.body_q[w] = x0
    b.body_mass[w] = spec.mass
    b.body_inv_mass[w] = 1.0 / spec.mass
    b.body_inertia[w] = wp.mat33(*inertia.ravel())
    b.body_inv_inertia[w] = wp.mat33(*np.linalg.inv(inertia).ravel())
    b.joint_X_p[w] = x0
    mesh, scale, off = _block_geometry(spec)
    xf = wp.transform(wp.vec3(off[0], 0.0, off[1]), wp.quat_identity())
    g = 3 * w
    b.shape_material_mu[g] = spec.mu_ground
    b.shape_material_mu[g + 1] = spec.mu_ground
    b.shape_material_mu[g + 2] = spec.mu_tool
    for k in (g + 1, g + 2):
        b.shape_source[k] = mesh
        b.shape_scale[k] = scale
        b.shape_transform[k] = xf
        b.shape_collision_radius[k] = _hull_radius(mesh, scale)
