"""The MuJoCo backend on MuJoCo Warp (`sim.backend = "mujoco"` with `sim.device = "cuda"`, or
`sim.mujoco.engine = "warp"`): the MJCF of `sims.backends.mujoco_flex.build_mjcf`, the
trilinear tool flex, all the episodes of a batch as the worlds of one MuJoCo Warp model.

Batching. Each world's MJCF is compiled by MuJoCo (C) as the C engine compiles it, with one
difference: every gripper is compiled at the world origin (`COMPILED_GRIPPER_POSE`) and put at
its episode's start pose by its joints (slide x, slide z, hinge), so the tool — whose flex
rest shape MuJoCo stores in world coordinates at compile time, and which MuJoCo Warp does not
batch — is the same in every world. (In MuJoCo C the two placements give the same step 0 to
1e-16 m; later steps differ by the rounding of a chaotic contact, as any two float builds.)
One template model holds every world's block mesh; the per-world fields MuJoCo Warp batches
(marked "*" in `mujoco_warp._src.types.Model`: body pose, mass, inertia and its frame, geom
mesh id, pose, size, bounding sphere and box, friction, ...) take each world's compiled
values, and every other field must be the same in every world (else the batch is refused
naming the field). The template's block has a rotated inertia frame, so MuJoCo Warp takes its
general path for every block (a block whose inertia frame is the body frame is a "simple"
body in MuJoCo C, a structural flag MuJoCo Warp does not batch). MuJoCo Warp's flex–mesh
collider is handed model-wide polygon ids (`_give_flex_collider_model_wide_ids`), so each world
meets its own block's faces and a batched episode is bitwise the episode alone on the CPU.

Physics differences from MuJoCo C: float32; the CG solver (MuJoCo Warp refuses Newton for a
flex under the discrete integrator), whose iteration count is set by the slowest world of the
batch (`timings()["capped_substeps"]` counts world-substeps that stopped at the cap); no
MuJoCo warnings — a world whose qpos, qvel or qacc goes non-finite or beyond mjMAXVAL (MuJoCo
C's bad-state checks), or whose contacts overflow the buffers (`sim.mujoco.warp_contacts`,
`warp_constraints`), fails alone and is frozen with the finished worlds.

Labels are reduced per world on the device after every substep, mirroring
`MujocoFlexBackend._flush` (`_mujoco_warp_kernels`), and one packed (B, 25) row per world
plus the tool surface come back per control period.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp
from mujoco_warp._src import collision_flex as mjw_collision_flex
from mujoco_warp._src import types as mjw_types

from sims.backends import _mujoco_warp_kernels as K
from sims.backends.device_batch import DeviceBackend, DeviceBatch, allocate_worlds
from sims.backends.mujoco_flex import MujocoFlexBackend, build_mjcf
from sims.config import GenerationConfig
from sims.scene import EpisodeSpec
from sims.tool import Tool, gripper_to_world

wp.config.quiet = True

COMPILED_GRIPPER_POSE = np.zeros(3)
"""(x, z, θ) every world's gripper body is compiled at; its joints carry it from there."""
SOLVER = "CG"
"""MuJoCo Warp 4.0.0 refuses the Newton solver for a flex under the discrete integrator."""
FAILURE_REASONS = {
    K.FAIL_BADQPOS: "mujoco-warp: non-finite or huge qpos/qvel (simulation exploded)",
    K.FAIL_BADQACC: "mujoco-warp: non-finite or huge qacc (simulation unstable; MuJoCo C "
    "warns mjWARN_BADQACC)",
    K.FAIL_OVERFLOW: "mujoco-warp: contact or constraint buffer overflow (raise "
    "sim.mujoco.warp_contacts / sim.mujoco.warp_constraints)",
}
_FAIL_OVERFLOWS = int(
    mjw_types.OverflowType.NEFC
    | mjw_types.OverflowType.NJMAX_NNZ
    | mjw_types.OverflowType.BROADPHASE
    | mjw_types.OverflowType.NARROWPHASE
    | mjw_types.OverflowType.CCD
)
_ITERATION_CAP = int(mjw_types.OverflowType.ITERATIONS)
_STRUCTURE_FIELDS = (
    "body_simple",
    "body_sameframe",
    "dof_simplenum",
    "geom_sameframe",
    "mapM2D",
    "mapD2M",
    "mapM2M",
    "dof_length",
)
"""Non-batched fields that may differ between worlds: the template takes MuJoCo's general
path for every block (see the module docstring; mesh_*, bvh_*, M_*, qLD_* fields follow it);
dof_length (the block's size) weighs velocities for sleeping only, which is off."""
_STRUCTURE_PREFIXES = ("mesh_", "bvh_", "M_", "qLD_", "qD_")
_TEMPLATE_INERTIA = (2e-3, 3e-3, 2.5e-3, 0.0, 2e-4, 0.0)
"""Full inertia (kg·m²) of the template's block: its principal frame is rotated, so the block
is not a "simple" body; every world's own inertia replaces it."""
_FIELD_RTOL = 1e-9  # same text compiled twice: equal but for rounding in derived quantities
_FIELD_ATOL = 1e-12


def _batchable_fields() -> list[str]:
    """Model fields MuJoCo Warp batches per world ("*" leading dimension) that MuJoCo has."""
    out = []
    for f in dataclasses.fields(mjw_types.Model):
        shape = getattr(f.type, "shape", ())
        if shape and shape[0] == "*" and hasattr(mujoco.MjModel, f.name):
            out.append(f.name)
    return out


def _model_array_fields() -> list[str]:
    """Non-batched array fields of MuJoCo Warp's Model that MuJoCo has."""
    out = []
    for f in dataclasses.fields(mjw_types.Model):
        shape = getattr(f.type, "shape", None)
        if shape and shape[0] != "*" and hasattr(mujoco.MjModel, f.name):
            out.append(f.name)
    return out


FLEX_POLYGON_IDS = "drc_flex_mesh_polymap"
"""Attribute of a MuJoCo Warp Model holding `mesh_polymap` as model-wide polygon ids, which its
flex–mesh collider is given in place of `mesh_polymap` (`_give_flex_collider_model_wide_ids`)."""


def _model_wide_polygon_ids(mjm: mujoco.MjModel) -> np.ndarray:
    """`mesh_polymap` (the polygons at each mesh vertex) with every id offset by its mesh's
    first polygon (`mesh_polyadr`): MuJoCo numbers them within their mesh."""
    out = mjm.mesh_polymap.copy()
    for mesh in range(mjm.nmesh):
        first = mjm.mesh_vertadr[mesh]
        for v in range(first, first + mjm.mesh_vertnum[mesh]):
            adr = mjm.mesh_polymapadr[v]
            out[adr : adr + mjm.mesh_polymapnum[v]] += mjm.mesh_polyadr[mesh]
    return out


def _give_flex_collider_model_wide_ids() -> None:
    """MuJoCo Warp 4.0.0's flex–mesh collider (`collision_flex._collide_mesh_convex`) reads
    the per-mesh polygon ids of `mesh_polymap` as model-wide ones (its rigid colliders add
    `mesh_polyadr`; it does not): a world whose block is not the template's first mesh takes
    its contact normals from the first mesh's faces, and the last world's vertex reads run past
    the end of `mesh_vert` into whatever memory follows, so its contacts differ from run to run.
    The one launch of that collider (`_detect_elem_geom_candidates`) is wrapped to pass the
    model's `FLEX_POLYGON_IDS` as `mesh_polymap`; every other collider keeps MuJoCo's ids."""
    detect = mjw_collision_flex._detect_elem_geom_candidates
    if getattr(detect, "passes_model_wide_ids", False):
        return

    def detect_with_model_wide_ids(m: Any, d: Any, ws: Any) -> None:
        ids = getattr(m, FLEX_POLYGON_IDS, None)
        if ids is None:
            return detect(m, d, ws)
        shared, m.mesh_polymap = m.mesh_polymap, ids
        try:
            return detect(m, d, ws)
        finally:
            m.mesh_polymap = shared

    detect_with_model_wide_ids.passes_model_wide_ids = True  # type: ignore[attr-defined]
    mjw_collision_flex._detect_elem_geom_candidates = detect_with_model_wide_ids


if mjw.__version__ == "4.0.0":  # the version pinned (drc[mujoco-gpu]) and found to need it
    _give_flex_collider_model_wide_ids()


def _structural(name: str) -> bool:
    return name in _STRUCTURE_FIELDS or name.startswith(_STRUCTURE_PREFIXES)


def _prism(spec: EpisodeSpec) -> np.ndarray:
    half = spec.depth / 2
    return np.concatenate([np.insert(spec.vertices, 1, y, axis=1) for y in (-half, half)])


class MujocoWarpBackend(DeviceBackend):
    """MuJoCo Warp: `sim.mujoco.worlds` episodes per batch as the worlds of one model on
    Warp's device `sim.device`; see the module docstring."""

    name = "mujoco"

    kernels = "MuJoCo Warp kernels"

    def __init__(self, cfg: GenerationConfig):
        self.opts = cfg.sim.mujoco
        super().__init__(cfg)
        # The MJCF of the C engine with the solver MuJoCo Warp runs.
        self._mjcf_cfg = cfg.model_copy(
            update={
                "sim": cfg.sim.model_copy(
                    update={"mujoco": self.opts.model_copy(update={"solver": SOLVER})}
                )
            }
        )

    def cache_marker(self, worlds: int) -> Path:
        return _cache_marker(self.device)

    @staticmethod
    def versions() -> dict[str, str]:
        return {
            "mujoco": mujoco.__version__,
            "mujoco-warp": mjw.__version__,
            "warp-lang": wp.__version__,
        }

    def settings(self) -> dict[str, object]:
        o = self.opts
        stepping = self.configured_stepping(o.dt)  # what a batch runs
        return {
            "engine": "warp",
            "device": self.device,
            "worlds": o.worlds,
            "dt": stepping.dt,
            "substeps_per_control_period": stepping.substeps,
            "integrator": "discrete",
            "solver": SOLVER,
            "iterations": o.iterations,
            "cone": "elliptic",
            "impratio": o.impratio,
            "tool_model": f"flexcomp dof={o.tool_dof}",
            "elasticity_damping": o.damping,
            "grip_armature": o.armature,
            "tool_solref": list(o.tool_solref),
            "tool_solimp": list(o.tool_solimp),
            "ground_solref": list(o.ground_solref),
            "ground_solimp": list(o.ground_solimp),
            "contacts_per_world": o.warp_contacts,
            "constraints_per_world": o.warp_constraints,
            "solver_tolerance": o.warp_tolerance,
            "graph_capture": o.warp_graph_capture,
            "float": "float32",
        }


def _cache_marker(device: str) -> Path:
    """A file in Warp's kernel cache saying MuJoCo Warp's kernels compiled for this device kind."""
    root = Path(wp.config.kernel_cache_dir or Path.home() / ".cache" / "warp")
    kind = "cuda" if device.startswith("cuda") else "cpu"
    return root / f"drc-mujoco-warp-ready-{wp.__version__}-{mjw.__version__}-{kind}"


class _Batch(DeviceBatch):
    """One MuJoCo Warp model and data of B worlds and the label kernels of each substep; the
    worlds' shared arrays are `w` (`WorldArrays`)."""

    rows = K.ResultRow
    failure_reasons = FAILURE_REASONS
    failure_prefix = "mujoco-warp"

    def __init__(self, owner: MujocoWarpBackend, specs: list[EpisodeSpec]):
        super().__init__(owner, specs, owner.opts.dt, owner.opts.warp_graph_capture)
        self.opts = o = owner.opts
        tools = {s.tool for s in specs}
        if len(tools) != 1:
            raise ValueError("all episodes of a batch need the same tool")
        self.tool = tool = tools.pop().simulated(o)

        mjm, batched = self._compile(specs, tool)
        self.mjm = mjm
        self._index(mjm)
        mjd, node_of = self._flex_nodes(mjm, tool)
        self.m = self._put_model(mjm, batched)
        self.d = mjw.put_data(
            mjm, mjd, nworld=self.B, nconmax=o.warp_contacts, njmax=o.warp_constraints
        )
        qpos = self._start_configuration(specs)

        dev = self.device
        self.w = allocate_worlds(specs, node_of[tool.surface_nodes], K.ResultRow.WIDTH, dev)
        self.surface_tris = tool.surface_triangles.copy()
        offset = np.array([s.block_pose0[:2] for s in specs], np.float32)
        self.block_offset = wp.array(offset, dtype=wp.vec2, device=dev)
        self.good_qpos = wp.array(qpos.astype(np.float32), dtype=float, device=dev)
        self.sub = wp.zeros((self.B, 3), dtype=wp.float64, device=dev)
        self.capped = wp.zeros(self.B, dtype=wp.int32, device=dev)

    # ------------------------------------------------------------------ building
    def _index(self, mjm: mujoco.MjModel) -> None:
        """The ids and addresses the kernels read: block body and geoms, joints' qpos/dof."""
        self.block_body = mjm.body("block").id
        self.block_geom = mjm.geom("block").id
        self.ground_geom = mjm.geom("ground").id
        self.block_q = int(mjm.jnt_qposadr[mjm.joint("block_x").id])
        self.block_v = int(mjm.jnt_dofadr[mjm.joint("block_x").id])
        grip = [mjm.joint(f"grip_{k}") for k in ("x", "z", "theta")]
        self.grip_q = wp.vec3i(*[int(j.qposadr[0]) for j in grip])
        self.grip_v = wp.vec3i(*[int(j.dofadr[0]) for j in grip])

    def _flex_nodes(self, mjm: mujoco.MjModel, tool: Tool) -> tuple[mujoco.MjData, np.ndarray]:
        """MuJoCo data at the compiled pose and, per tool node, its flex vertex (matched by
        rest position: a flexcomp numbers its grid its own way)."""
        mjd = mujoco.MjData(mjm)
        mujoco.mj_kinematics(mjm, mjd)
        mujoco.mj_flex(mjm, mjd)
        node_of = MujocoFlexBackend._match_nodes(
            mjd.flexvert_xpos, gripper_to_world(COMPILED_GRIPPER_POSE, tool.nodes)
        )
        self.nflexvert = int(mjm.nflexvert)
        return mjd, node_of

    def _put_model(self, mjm: mujoco.MjModel, batched: dict[str, np.ndarray]) -> Any:
        """MuJoCo Warp's model of B worlds: the template with each world's batched values
        (`_compile`) and the solver tolerance of the options."""
        o = self.opts
        m = mjw.put_model(mjm, batch_sizes={k: self.B for k in batched})
        for name, values in batched.items():
            arr = getattr(m, name)
            arr.assign(values.reshape(arr.shape + tuple(getattr(arr.dtype, "_shape_", ()))))
        ids = wp.array(_model_wide_polygon_ids(mjm), dtype=int, device=self.device)
        setattr(m, FLEX_POLYGON_IDS, ids)
        m.opt.warn_overflow = 0  # reported per world through `check_worlds` instead
        m.opt.tolerance.fill_(o.warp_tolerance)
        m.opt.ls_tolerance.fill_(o.warp_tolerance)
        return m

    def _start_configuration(self, specs: list[EpisodeSpec]) -> np.ndarray:
        """Every world's qpos (B, nq) at its episode's start, written into the data at rest."""
        qpos = np.tile(self.mjm.qpos0, (self.B, 1))
        qpos[:, self.block_q + 2] = [s.block_pose0[2] for s in specs]
        ee0 = np.stack([s.ee_pose0 for s in specs])
        qpos[:, list(self.grip_q)] = ee0 - COMPILED_GRIPPER_POSE
        self.d.qpos.assign(qpos.astype(np.float32))
        self.d.qvel.zero_()
        return qpos

    def _compile(
        self, specs: list[EpisodeSpec], tool: Tool
    ) -> tuple[mujoco.MjModel, dict[str, np.ndarray]]:
        """The template model (world 0's scene with every world's block mesh) and the
        per-world values (B, ...) of each batched field that differs between worlds."""
        cfg, dt = self.owner._mjcf_cfg, self.dt
        texts = [build_mjcf(s, cfg, dt, tool, COMPILED_GRIPPER_POSE) for s in specs]
        mspec = mujoco.MjSpec.from_string(texts[0])
        for w, s in enumerate(specs[1:], start=1):
            mesh = mspec.add_mesh()
            mesh.name = f"block_{w}"
            mesh.uservert = _prism(s).ravel().tolist()
        mspec.body("block").fullinertia = list(_TEMPLATE_INERTIA)
        template = mspec.compile()
        bid, gid = template.body("block").id, template.geom("block").id
        if template.body_simple[bid] != 0:
            raise RuntimeError("the template block is a simple body; MuJoCo changed its rule")
        mesh_ids = [template.mesh("block").id] + [
            template.mesh(f"block_{w}").id for w in range(1, len(specs))
        ]
        first_text = mujoco.MjModel.from_xml_string(texts[0])
        batchable = [
            k
            for k in _batchable_fields()
            if getattr(template, k).shape == getattr(first_text, k).shape
        ]
        others = _model_array_fields()
        values = {k: np.empty((len(specs), *getattr(template, k).shape)) for k in batchable}
        first: mujoco.MjModel | None = None
        for w, text in enumerate(texts):
            mw = mujoco.MjModel.from_xml_string(text)
            for k in batchable:
                values[k][w] = getattr(mw, k)
            values["geom_dataid"][w, gid] = mesh_ids[w]
            adr, n = template.mesh_vertadr[mesh_ids[w]], template.mesh_vertnum[mesh_ids[w]]
            if n != mw.mesh_vertnum[0] or not np.allclose(
                template.mesh_vert[adr : adr + n], mw.mesh_vert[: mw.mesh_vertnum[0]]
            ):
                raise RuntimeError(f"world {w}'s block mesh differs in the template model")
            if first is None:
                first = mw
                continue
            for k in others:
                if _structural(k):
                    continue
                a, b = getattr(first, k), getattr(mw, k)
                if a.shape != b.shape or not np.allclose(a, b, rtol=_FIELD_RTOL, atol=_FIELD_ATOL):
                    raise ValueError(
                        f"MuJoCo Warp batches cannot differ in {k!r} (episodes {specs[0].index} "
                        f"and {specs[w].index}): run them in separate batches"
                    )
        batched = {
            k: v
            for k, v in values.items()
            if not np.array_equal(v, v[:1]) or not np.array_equal(v[0], getattr(template, k))
        }
        return template, batched

    # ------------------------------------------------------------------ stepping
    def _substep(self) -> None:
        m, d, B = self.m, self.d, self.B
        width = max(self.mjm.nq, self.mjm.nv)
        self._launch(
            K.hold_frozen,
            (B, width),
            self.good_qpos,
            self.mjm.nq,
            self.mjm.nv,
            outputs=[d.qpos, d.qvel, d.qacc_warmstart],
        )
        mjw.step(m, d)
        c = d.contact
        self._launch(
            K.accumulate_contacts,
            d.naconmax,
            d.nacon,
            d.naconmax,
            c.worldid,
            c.geom,
            c.pos,
            c.frame,
            c.efc_address,
            d.efc.force,
            self.block_geom,
            self.ground_geom,
            self.block_body,
            d.xpos,
            d.xmat,
            outputs=[self.sub],
        )
        self._launch(
            K.tool_penetration,
            (B, self.nflexvert),
            d.flexvert_xpos,
            d.xpos,
            d.xmat,
            self.block_body,
        )
        self._launch(
            K.check_worlds,
            B,
            d.qpos,
            d.qvel,
            d.qacc,
            self.mjm.nq,
            self.mjm.nv,
            d.overflow,
            _FAIL_OVERFLOWS,
            _ITERATION_CAP,
            d.xpos,
            d.xmat,
            self.block_body,
            outputs=[self.sub, self.capped],
        )

    def _pack(self) -> None:
        d = self.d
        mjw.fwd_kinematics(self.m, d)  # the surface at the period's end (C: mj_kinematics)
        self._launch(
            K.pack_results,
            self.B,
            d.qpos,
            d.qvel,
            self.block_q,
            self.block_v,
            self.block_offset,
            self.capped,
            self.mjm.nq,
            outputs=[self.good_qpos],
        )

    def _surface_positions(self) -> Any:
        return self.d.flexvert_xpos

    def _begin_period(self, delta: np.ndarray) -> None:
        """The period's deltas, and each gripper's joints set moving along them."""
        super()._begin_period(delta)
        self._launch(
            K.set_grip,
            self.B,
            self.grip_q,
            self.grip_v,
            wp.vec3(*COMPILED_GRIPPER_POSE),
            1.0 / self.period,
            outputs=[self.d.qpos, self.d.qvel],
        )

    def _on_rows(self, out: np.ndarray, valid: np.ndarray) -> None:
        self.timing["capped_substeps"] = int(out[:, K.ResultRow.CAPPED].sum())


MujocoWarpBackend.batch_cls = _Batch
