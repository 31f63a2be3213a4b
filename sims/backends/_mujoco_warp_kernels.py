"""Warp kernels of the MuJoCo Warp engine: the gripper's joints, frozen worlds, and the
per-world reductions of MuJoCo Warp's contacts into labels on the device, mirroring
`sims.backends.mujoco_flex.MujocoFlexBackend._flush` (MuJoCo C) term by term.

Conventions (world frame, SI): x along the table, z up, y depth; a planar pose is (x, z, θ),
θ counter-clockwise in x–z; planar moments τ = rx·fz − rz·fx. MuJoCo Warp computes in
float32; the accumulators are float64.

Every kernel takes the batch's `WorldArrays` (`_device_kernels`; shapes and units there) first;
its accumulators env, tool_acc and pen are summed over the substeps of a control period; the
centroid's weights Σ w_n, Σ w_n·px, Σ w_n·pz count only the substeps whose total tool normal
force exceeds CONTACT_FORCE_EPS, so each substep's go first into sub[w] (B, 3) float64 and
are folded in by `check_worlds`.
"""

from __future__ import annotations

import warp as wp

from sims.backends._device_kernels import (
    PackedRow,
    WorldArrays,
    add_centroid_weight,
    add_tool_force,
    nearest_vertex,
    record_ground_depth,
    record_tool_depth,
)
from sims.labels import CONTACT_FORCE_EPS

# Failure codes (per world; the first one seen is kept; 0 is a world going on).
FAIL_BADQPOS = 1  # qpos or qvel non-finite or beyond MuJoCo's mjMAXVAL
FAIL_BADQACC = 2  # qacc non-finite or beyond mjMAXVAL (MuJoCo C warns mjWARN_BADQACC)
FAIL_OVERFLOW = 3  # a contact or constraint buffer overflowed: contacts were dropped

MJ_MAXVAL = wp.constant(1.0e10)  # MuJoCo's mjMAXVAL: mj_checkPos/Vel/Acc call larger "bad"
_EPS = wp.constant(CONTACT_FORCE_EPS)
_FAIL_BADQPOS = wp.constant(FAIL_BADQPOS)
_FAIL_BADQACC = wp.constant(FAIL_BADQACC)
_FAIL_OVERFLOW = wp.constant(FAIL_OVERFLOW)


@wp.func
def _bad(x: float) -> bool:
    return not wp.isfinite(x) or wp.abs(x) > MJ_MAXVAL


@wp.kernel
def set_grip(
    worlds: WorldArrays,
    grip_q: wp.vec3i,
    grip_v: wp.vec3i,
    compiled_pose: wp.vec3,
    inv_period: float,
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
):
    """Start a control period: each gripper's joints at its pose (relative to the pose the
    gripper was compiled at), moving at the period's constant planar velocity."""
    w = wp.tid()
    if worlds.frozen[w] != 0:
        return
    a = worlds.pose_from[w]
    d = worlds.pose_delta[w]
    for k in range(3):
        qpos[w, grip_q[k]] = a[k] - compiled_pose[k]
        qvel[w, grip_v[k]] = d[k] * inv_period


@wp.kernel
def hold_frozen(
    worlds: WorldArrays,
    good_qpos: wp.array2d[float],
    nq: int,
    nv: int,
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    qacc_warmstart: wp.array2d[float],
):
    """Hold a frozen world (finished or failed) at its last good configuration, at rest."""
    w, i = wp.tid()
    if worlds.frozen[w] == 0:
        return
    if i < nq:
        qpos[w, i] = good_qpos[w, i]
    if i < nv:
        qvel[w, i] = 0.0
        qacc_warmstart[w, i] = 0.0


@wp.func
def _block_pose(xpos: wp.vec3, xmat: wp.mat33) -> wp.vec3:
    """Planar pose (x, z, θ) of the block body (cos θ = R00, sin θ = R20, as MuJoCo C's
    labels read them)."""
    return wp.vec3(xpos[0], xpos[2], wp.atan2(xmat[2, 0], xmat[0, 0]))


@wp.kernel
def accumulate_contacts(
    worlds: WorldArrays,
    nacon: wp.array[int],
    naconmax: int,
    worldid: wp.array[int],
    geom: wp.array[wp.vec2i],
    pos: wp.array[wp.vec3],
    frame: wp.array[wp.mat33],
    efc_address: wp.array2d[int],
    efc_force: wp.array2d[float],
    block_geom: int,
    ground_geom: int,
    block_body: int,
    xpos: wp.array2d[wp.vec3],
    xmat: wp.array2d[wp.mat33],
    sub: wp.array2d[wp.float64],
):
    """The block's contacts of this substep: ground forces onto the nearest polygon vertex,
    tool forces into the wrench about the CoM and the normal-force weights."""
    c = wp.tid()
    if c >= wp.min(nacon[0], naconmax):
        return
    g = geom[c]
    if g[0] != block_geom and g[1] != block_geom:
        return
    w = worldid[c]
    if worlds.frozen[w] != 0:
        return
    # (normal, tangent 1, tangent 2) in the contact frame: the contact's first 3 rows
    # (elliptic cones), zero where the contact is not in the solver.
    f = wp.vec3(0.0)
    if efc_address[c, 0] >= 0:
        for k in range(3):
            a = efc_address[c, k]
            if a >= 0:
                f[k] = efc_force[w, a]
    F = frame[c]  # rows: normal, tangents; world force of side 0 on side 1 = Fᵀ f
    fx = F[0, 0] * f[0] + F[1, 0] * f[1] + F[2, 0] * f[2]
    fz = F[0, 2] * f[0] + F[1, 2] * f[1] + F[2, 2] * f[2]
    if g[0] == block_geom:
        fx = -fx
        fz = -fz
    p = pos[c]
    X = xpos[w, block_body]
    if g[0] == ground_geom or g[1] == ground_geom:
        pose = _block_pose(X, xmat[w, block_body])
        v = nearest_vertex(w, pose, p[0], p[2], worlds.verts, worlds.nverts)
        wp.atomic_add(worlds.env, w, v, wp.vec2d(wp.float64(fx), wp.float64(fz)))
        return
    add_tool_force(worlds.tool_acc, w, fx, fz, p, X)
    add_centroid_weight(sub, w, 0, wp.max(f[0], 0.0), p)


@wp.kernel
def tool_penetration(
    worlds: WorldArrays,
    flexvert_xpos: wp.array2d[wp.vec3],
    xpos: wp.array2d[wp.vec3],
    xmat: wp.array2d[wp.mat33],
    block_body: int,
):
    """Depth of each tool vertex inside its world's block prism (`sims.tool.penetration_depth`)."""
    w, i = wp.tid()
    if worlds.frozen[w] != 0:
        return
    q = flexvert_xpos[w, i]
    if wp.abs(q[1]) < worlds.half_depth[w]:
        pose = _block_pose(xpos[w, block_body], xmat[w, block_body])
        record_tool_depth(w, pose, q, worlds.verts, worlds.nverts, worlds.pen)


@wp.kernel
def check_worlds(
    worlds: WorldArrays,
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    qacc: wp.array2d[float],
    nq: int,
    nv: int,
    overflow: wp.array[int],
    fail_mask: int,
    iter_mask: int,
    xpos: wp.array2d[wp.vec3],
    xmat: wp.array2d[wp.mat33],
    block_body: int,
    sub: wp.array2d[wp.float64],
    capped: wp.array[wp.int32],
):
    """Per world after a substep: fold the substep's contact centroid into the period's
    (when its normal force counts as contact), the block's depth below the ground, and the
    checks MuJoCo C makes after a step (bad qpos/qvel/qacc) plus buffer overflows; counts
    the substeps whose solver stopped at its iteration cap."""
    w = wp.tid()
    flags = overflow[w]
    overflow[w] = 0
    if worlds.frozen[w] != 0:
        sub[w, 0] = wp.float64(0.0)
        sub[w, 1] = wp.float64(0.0)
        sub[w, 2] = wp.float64(0.0)
        return
    tool = worlds.tool_acc
    if sub[w, 0] > wp.float64(_EPS):
        for k in range(3):
            tool[w, 3 + k] = tool[w, 3 + k] + sub[w, k]
    for k in range(3):
        sub[w, k] = wp.float64(0.0)
    pose = _block_pose(xpos[w, block_body], xmat[w, block_body])
    record_ground_depth(w, pose, worlds.verts, worlds.nverts, worlds.pen)
    if (flags & iter_mask) != 0:
        capped[w] = capped[w] + 1
    code = wp.int32(0)
    for i in range(nq):
        if _bad(qpos[w, i]):
            code = _FAIL_BADQPOS
    for i in range(nv):
        if _bad(qvel[w, i]):
            code = _FAIL_BADQPOS
    if code == 0:
        for i in range(nv):
            if _bad(qacc[w, i]):
                code = _FAIL_BADQACC
    if code == 0 and (flags & fail_mask) != 0:
        code = _FAIL_OVERFLOW
    if code != 0:
        wp.atomic_cas(worlds.fail, w, 0, code)


class ResultRow(PackedRow):
    """`PackedRow`, then the substeps whose solver hit its iteration cap."""

    CAPPED = PackedRow.WIDTH
    WIDTH = PackedRow.WIDTH + 1


_ROW_CAPPED = wp.constant(ResultRow.CAPPED)


@wp.kernel
def pack_results(
    worlds: WorldArrays,
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    block_q: int,
    block_v: int,
    block_offset: wp.array[wp.vec2],
    capped: wp.array[wp.int32],
    nq: int,
    good_qpos: wp.array2d[float],
):
    """Per world: the block's pose and velocity and the capped substeps into its
    `ResultRow` in `worlds.out` (B, ResultRow.WIDTH; the labels are
    `_device_kernels.pack_labels`'); a world still going keeps its configuration as the one
    to freeze at."""
    w = wp.tid()
    out = worlds.out
    off = block_offset[w]
    out[w, 0] = wp.float64(qpos[w, block_q] + off[0])
    out[w, 1] = wp.float64(qpos[w, block_q + 1] + off[1])
    out[w, 2] = wp.float64(qpos[w, block_q + 2])
    for k in range(3):
        out[w, 3 + k] = wp.float64(qvel[w, block_v + k])
    out[w, _ROW_CAPPED] = wp.float64(capped[w])
    if worlds.frozen[w] == 0 and worlds.fail[w] == 0:
        for i in range(nq):
            good_qpos[w, i] = qpos[w, i]
