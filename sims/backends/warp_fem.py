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

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import newton
import numpy as np
import warp as wp

from sims.backends import _warp_kernels as K
from sims.backends.device_batch import DeviceBackend, DeviceBatch
from sims.config import GenerationConfig
from sims.scene import EpisodeSpec, shape_polygon
from sims.tool import Tool, gripper_to_world

wp.config.quiet = True
_LOG = logging.getLogger(__name__)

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


def vbd_iterations(cells: int) -> int:
    """VBD iterations per substep for a tool of `cells` hex cells per edge: Gauss–Seidel needs
    a count that grows as the square of the nodes along an edge for the tool's slowest (whole
    body) mode, so VBD_ITERATIONS_AT_3_CELLS · (cells/3)²: 320 at 6 cells, where the tilted
    tool rests within 0.1 mm / 0.1° (150: 0.18 mm)."""
    return int(np.ceil(VBD_ITERATIONS_AT_3_CELLS * (cells / 3) ** 2))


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
        self._tools: dict[tuple, _Tool] = {}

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
        # The backend's own effective material (sim.warp.youngs_scale, poissons_ratio; 1 and
        # None reproduce the tool's E and ν exactly).
        youngs = spec.tool_youngs_modulus * o.youngs_scale
        poisson = spec.tool_poissons_ratio if o.poissons_ratio is None else o.poissons_ratio
        key = (
            spec.tool_size,
            spec.tool_cells,
            youngs,
            poisson,
            spec.tool_density,
            spec.tool_grip_width,
        )
        if key in self._tools:
            return self._tools[key]
        desc = Tool.from_spec(spec)
        mesh = desc.mesh
        mu, lam = lame(youngs, poisson)
        tb = newton.ModelBuilder(gravity=(0.0, 0.0, -spec.gravity))
        tb.add_soft_mesh(
            pos=(0.0, 0.0, 0.0),
            rot=wp.quat_identity(),
            scale=1.0,
            vel=(0.0, 0.0, 0.0),
            vertices=mesh.vertices.tolist(),
            indices=mesh.tets.ravel().tolist(),
            density=spec.tool_density,
            k_mu=mu,
            k_lambda=lam,
            k_damp=vbd_damping(o.stiffness_damping, youngs),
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
        self._tools[key] = tool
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
    """One model of B worlds on the device, its solver, graphs and label accumulators."""

    def __init__(self, owner: WarpFemBackend, specs: list[EpisodeSpec]):
        self.owner, self.specs = owner, specs
        o = owner.opts
        self.opts = o
        self.device = owner.device
        self.B = B = len(specs)
        self._set_timing(specs, o.dt)
        self.failure_prefix = "warp"
        self.rows, self.failure_reasons = K.ResultRow, FAILURE_REASONS
        tools = [owner._tool(s) for s in specs]
        self.tools = tools

        tool = tools[0]
        if any(t is not tool for t in tools):
            raise ValueError("all episodes of a batch need the same tool")
        b = _replicated_builder(owner, specs, tool)
        n_p = len(tool.local)
        self.p_start = np.arange(B + 1) * n_p
        self.world_body = np.arange(B, dtype=np.int32)
        roles = np.tile(np.array([1, 2, 3], np.int32), B)  # ground, block↔ground, block↔tool
        # One colouring per tool, repeated per world: each world's Gauss–Seidel order is the
        # same whatever the batch, so an episode gives the same result alone or batched.
        offsets = self.p_start[:-1, None]
        b.set_coloring([(offsets + g[None, :]).ravel() for g in tool.colors])
        b.body_color_groups = [np.arange(B, dtype=int)]

        local = np.tile(tool.local, (B, 1)).astype(np.float32)
        pinned = np.tile(tool.pinned, B).astype(np.int32)
        pworld = np.repeat(np.arange(B), n_p)
        ee0 = np.stack([s.ee_pose0 for s in specs])
        q0 = gripper_to_world(ee0[pworld], local)

        dev = self.device
        self.model = model = b.finalize(device=dev)
        model.particle_q.assign(q0.astype(np.float32))
        model.soft_contact_ke = o.tool_contact_stiffness
        model.soft_contact_kd = o.tool_contact_damping
        model.soft_contact_mu = specs[0].mu_tool
        if any(abs(s.mu_tool - specs[0].mu_tool) > 1e-12 for s in specs):
            raise ValueError("all episodes of a batch need the same tool friction")
        self.pipe = newton.CollisionPipeline(model, soft_contact_gap=o.soft_contact_gap)
        self.contacts = self.pipe.contacts()
        self.solver = newton.solvers.SolverVBD(
            model,
            iterations=owner.iterations(specs[0].tool_cells),
            friction_epsilon=o.friction_epsilon,
        )
        self.obs = self.solver.observables(
            {self.solver.ObservableKind.CONTACT_F}, contacts=self.contacts
        )
        self.s0, self.s1 = model.state(), model.state()
        self.control = model.control()

        # Per-world label and bookkeeping arrays on the device.
        nv = np.array([s.num_vertices for s in specs], np.int32)
        verts = np.zeros((B, K.MAX_VERTS, 2), np.float32)
        for w, s in enumerate(specs):
            verts[w, : s.num_vertices] = s.vertices
        self.nverts = wp.array(nv, dtype=int, device=dev)
        self.verts = wp.array(verts, dtype=wp.vec2, device=dev)
        self.half_depth = wp.array([s.depth / 2 for s in specs], dtype=float, device=dev)
        self.shape_role = wp.array(roles, dtype=wp.int32, device=dev)
        self.world_body_d = wp.array(self.world_body, dtype=wp.int32, device=dev)
        self.local = wp.array(local, dtype=wp.vec3, device=dev)
        self.pinned = wp.array(pinned, dtype=wp.int32, device=dev)
        self.pose_from = wp.array(ee0.astype(np.float32), dtype=wp.vec3, device=dev)
        self.pose_delta = wp.zeros(B, dtype=wp.vec3, device=dev)
        self.frozen = wp.zeros(B, dtype=wp.int32, device=dev)
        self.frozen_q = wp.zeros(model.particle_count, dtype=wp.vec3, device=dev)
        self.frozen_body_q = wp.zeros(B, dtype=wp.transform, device=dev)
        self.env = wp.zeros((B, K.MAX_VERTS), dtype=wp.vec2d, device=dev)
        self.tool_acc = wp.zeros((B, K.TOOL_FIELDS), dtype=wp.float64, device=dev)
        self.pen = wp.zeros(B, dtype=float, device=dev)
        self.fail = wp.zeros(B, dtype=wp.int32, device=dev)
        self.out = wp.zeros((B, K.RESULT_WIDTH), dtype=wp.float64, device=dev)
        nsurf = max(len(t.surface_index) for t in tools)
        if any(len(t.surface_index) != nsurf for t in tools):
            raise ValueError("all episodes of a batch need the same tool mesh")
        surf = np.stack([self.p_start[w] + t.surface_index for w, t in enumerate(tools)])
        self.surface = wp.array(surf.astype(np.int32), dtype=wp.int32, device=dev)
        self.surf_out = wp.zeros((B, nsurf), dtype=wp.vec3, device=dev)
        self.surface_tris = tools[0].surface_tris

        # Host bookkeeping.
        self.pose = ee0.copy()  # gripper pose at the start of the next period, float64
        self.time = np.zeros(B)
        self.reported = np.zeros(B, bool)  # failure already returned
        self.frozen_h = np.zeros(B, bool)
        self.last = np.array([s.block_pose0 for s in specs], float)  # last finite block pose
        self.counter = wp.zeros(2, dtype=wp.int32, device=dev)
        self.graph: Any = None
        self.capture = o.graph_capture
        self.label_kernels = True
        self.timing = {"solver": 0.0, "readback": 0.0, "labels": 0.0, "substeps": 0}

    # ------------------------------------------------------------------ stepping
    def _substep(self) -> None:
        """One solver substep of every world; the new state is copied back into `s0`."""
        m, s0, s1 = self.model, self.s0, self.s1
        dev = self.device
        wp.launch(
            K.drive_particles,
            m.particle_count,
            inputs=[
                m.particle_world,
                self.pinned,
                self.local,
                self.pose_from,
                self.pose_delta,
                self.frozen,
                self.frozen_q,
                self.counter,
                m.gravity,
                self.dt,
            ],
            outputs=[s0.particle_q, s0.particle_qd],
            device=dev,
        )
        wp.launch(
            K.freeze_bodies,
            self.B,
            inputs=[self.world_body_d, self.frozen, self.frozen_body_q],
            outputs=[s0.body_q, s0.body_qd],
            device=dev,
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
        m, dev = self.model, self.device
        c = self.contacts
        wp.launch(
            K.accumulate_rigid_contacts,
            c.rigid_contact_max,
            inputs=[
                c.rigid_contact_count,
                c.rigid_contact_shape0,
                c.rigid_contact_shape1,
                c.rigid_contact_point0,
                c.rigid_contact_point1,
                self.obs.contact_f,
                self.shape_role,
                m.shape_world,
                m.shape_body,
                s1.body_q,
                self.verts,
                self.nverts,
            ],
            outputs=[self.env],
            device=dev,
        )
        if c.soft_contact_max > 0:
            wp.launch(
                K.accumulate_soft_contacts,
                c.soft_contact_max,
                inputs=[
                    c.soft_contact_count,
                    c.rigid_contact_max,
                    c.soft_contact_shape,
                    c.soft_contact_body_pos,
                    c.soft_contact_normal,
                    self.obs.contact_f,
                    self.shape_role,
                    m.shape_world,
                    m.shape_body,
                    s1.body_q,
                ],
                outputs=[self.tool_acc],
                device=dev,
            )
        wp.launch(
            K.check_particles,
            m.particle_count,
            inputs=[
                s1.particle_q,
                m.particle_world,
                self.local,
                self.pose_from,
                self.pose_delta,
                self.frozen,
                self.world_body_d,
                s1.body_q,
                self.verts,
                self.nverts,
                self.half_depth,
                self.opts.max_tool_stretch,
            ],
            outputs=[self.pen, self.fail],
            device=dev,
        )
        wp.launch(
            K.check_blocks,
            self.B,
            inputs=[
                self.world_body_d,
                self.frozen,
                s1.body_q,
                s1.body_qd,
                self.verts,
                self.nverts,
                _BLOCK_RUNAWAY_SPEED,
            ],
            outputs=[self.pen, self.fail],
            device=dev,
        )

    def _run(self, nsub: int) -> None:
        """`nsub` substeps along the current deltas (a captured one-substep graph replayed
        where allowed); the period's labels are then packed into `out` and `surf_out`."""
        self.env.zero_()
        self.tool_acc.zero_()
        self.pen.zero_()
        self.counter.assign(np.array([0, max(nsub, 1)], np.int32))
        for _ in range(nsub):
            if self.graph is None and self.capture and self.timing["substeps"] > 0:
                try:
                    with wp.ScopedCapture(device=self.device) as cap:
                        self._substep()
                    self.graph = cap.graph
                except Exception as err:  # eager launches are slower, not wrong
                    _LOG.warning("graph capture failed (%s); launching kernels one by one", err)
                    self.capture = False
                    self._substep()  # the failed capture did not run the substep
                    self.timing["substeps"] += 1
                    continue
            if self.graph is not None:
                wp.capture_launch(self.graph)
            else:
                self._substep()
            self.timing["substeps"] += 1
        wp.launch(
            K.pack_results,
            self.B,
            inputs=[
                self.world_body_d,
                self.s0.body_q,
                self.s0.body_qd,
                self.env,
                self.tool_acc,
                self.pen,
                self.fail,
                1.0 / max(nsub, 1),
            ],
            outputs=[self.out],
            device=self.device,
        )
        wp.launch(
            K.gather_surface,
            (self.B, self.surf_out.shape[1]),
            inputs=[self.s0.particle_q, self.surface],
            outputs=[self.surf_out],
            device=self.device,
        )

    def _begin_period(self, delta: np.ndarray) -> None:
        self.pose_from.assign(self.pose.astype(np.float32))
        self.pose_delta.assign(delta.astype(np.float32))

    def _freeze(self, mask: np.ndarray) -> None:
        """Hold the worlds in `mask` still from now on (finite snapshot of their state)."""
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
        self.frozen_h |= mask
        self.frozen.assign(self.frozen_h.astype(np.int32))

    def _on_rows(self, out: np.ndarray, valid: np.ndarray) -> None:
        pose = out[:, K.ResultRow.POSE]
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


def _replicated_builder(owner: WarpFemBackend, specs: list[EpisodeSpec], tool: _Tool) -> Any:
    """One template world (ground, block, plane joint, tool) replicated len(specs) times,
    then each world's block, friction and start pose written into the copies."""
    o = owner.opts
    s0 = specs[0]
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
    t.add_shape_convex_hull(
        body,
        mesh=mesh,
        cfg=newton.ModelBuilder.ShapeConfig(
            mu=s0.mu_ground,
            ke=o.contact_stiffness,
            kd=o.contact_damping,
            density=0.0,
            gap=o.contact_gap,
            has_particle_collision=False,
        ),
    )
    t.add_shape_convex_hull(
        body,
        mesh=mesh,
        cfg=newton.ModelBuilder.ShapeConfig(
            mu=s0.mu_tool,
            ke=o.tool_contact_stiffness,
            kd=o.tool_contact_damping,
            density=0.0,
            gap=o.contact_gap,
            has_shape_collision=False,
            has_particle_collision=True,
        ),
    )
    j = t.add_joint_d6(
        -1,
        body,
        linear_axes=[JD(axis=(1, 0, 0)), JD(axis=(0, 0, 1))],
        angular_axes=[JD(axis=(0, 1, 0))],
    )
    t.add_articulation([j])
    t.add_builder(tool.builder)
    if (t.shape_count, t.body_count, t.joint_count) != (3, 1, 1):
        raise RuntimeError("unexpected template world layout")

    b = newton.ModelBuilder(gravity=(0.0, 0.0, -s0.gravity))
    b.rigid_gap = o.contact_gap
    b.replicate(t, len(specs))
    for w, spec in enumerate(specs):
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
        if spec.gravity != s0.gravity:
            b.world_gravity[w] = wp.vec3(0.0, 0.0, -spec.gravity)
    return b
