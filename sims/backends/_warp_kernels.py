"""Warp kernels of the Warp/Newton backend: the kinematic gripper, frozen worlds, and the
per-world contact reductions that turn the solver's contact forces into labels on the device
(the geometry, the packed row and the surface gather are `_device_kernels`).

Conventions (world frame, SI): x along the table, z up, y depth. A planar pose is (x, z, θ),
θ counter-clockwise seen with x right and z up, so a body rotated by θ has the 3D rotation
−θ about +y. Planar moments are τ = rx·fz − rz·fx (= −(r × f)_y).

The accumulators are `sims.backends.device_batch.WorldArrays`' env, tool_acc and pen (shapes
and units there), summed over the substeps of a control period; w_n, the centroid's weight,
is the normal force of each tool–block contact.
"""

from __future__ import annotations

import warp as wp

from sims.backends._device_kernels import (
    FAIL_NONE,
    nearest_vertex,
    planar_point,
    polygon_depth,
    record_ground_depth,
)

ROLE_GROUND = wp.constant(1)
ROLE_BLOCK_GROUND = wp.constant(2)  # block shape that touches the ground only
ROLE_BLOCK_TOOL = wp.constant(3)  # block shape that touches the tool particles only

# Failure codes (per world; the first one seen is kept; FAIL_NONE = 0 is a world going on).
FAIL_NONFINITE = 1
FAIL_TOOL_STRETCH = 2
FAIL_BLOCK_RUNAWAY = 3


@wp.kernel
def advance_substep(counter: wp.array[wp.int32]):
    """counter = [substep k within the period, substeps in the period]; k += 1."""
    counter[0] = counter[0] + 1


@wp.kernel
def drive_particles(
    particle_world: wp.array[wp.int32],
    pinned: wp.array[wp.int32],
    local: wp.array[wp.vec3],
    pose_from: wp.array[wp.vec3],
    pose_delta: wp.array[wp.vec3],
    frozen: wp.array[wp.int32],
    frozen_q: wp.array[wp.vec3],
    counter: wp.array[wp.int32],
    inv_period: float,
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
):
    """Pinned particles follow the gripper's linear path: at the end of substep k of n, the
    fraction (k + 1)/n of `pose_delta` along it (counter = [k, n]).

    `local` holds each particle's rest position in the gripper frame. A frozen world's
    particles are held at `frozen_q` with zero velocity."""
    p = wp.tid()
    frac = float(counter[0] + 1) / float(counter[1])
    w = particle_world[p]
    if frozen[w] != 0:
        particle_q[p] = frozen_q[p]
        particle_qd[p] = wp.vec3(0.0)
        return
    if pinned[p] == 0:
        return
    a = pose_from[w]
    d = pose_delta[w]
    x = a[0] + frac * d[0]
    z = a[1] + frac * d[1]
    th = a[2] + frac * d[2]
    lp = local[p]
    c = wp.cos(th)
    s = wp.sin(th)
    particle_q[p] = wp.vec3(x + c * lp[0] - s * lp[2], lp[1], z + s * lp[0] + c * lp[2])
    om = d[2] * inv_period
    particle_qd[p] = wp.vec3(
        d[0] * inv_period - om * (s * lp[0] + c * lp[2]),
        0.0,
        d[1] * inv_period + om * (c * lp[0] - s * lp[2]),
    )


@wp.kernel
def freeze_bodies(
    world_body: wp.array[wp.int32],
    frozen: wp.array[wp.int32],
    frozen_body_q: wp.array[wp.transform],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
):
    w = wp.tid()
    if frozen[w] != 0:
        b = world_body[w]
        body_q[b] = frozen_body_q[w]
        body_qd[b] = wp.spatial_vector()


@wp.func
def block_pose(q: wp.transform) -> wp.vec3:
    """Planar pose (x, z, θ) of a body transform (θ from the rotated body x axis)."""
    ex = wp.quat_rotate(wp.transform_get_rotation(q), wp.vec3(1.0, 0.0, 0.0))
    p = wp.transform_get_translation(q)
    return wp.vec3(p[0], p[2], wp.atan2(ex[2], ex[0]))


@wp.kernel
def accumulate_rigid_contacts(
    count: wp.array[int],
    shape0: wp.array[int],
    shape1: wp.array[int],
    point0: wp.array[wp.vec3],
    point1: wp.array[wp.vec3],
    contact_f: wp.array[wp.spatial_vector],
    shape_role: wp.array[wp.int32],
    shape_world: wp.array[wp.int32],
    shape_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    verts: wp.array2d[wp.vec2],
    nverts: wp.array[int],
    env: wp.array2d[wp.vec2d],
):
    """Ground forces on each world's block, summed onto the nearest polygon vertex (x–z)."""
    c = wp.tid()
    if c >= count[0]:
        return
    s0 = shape0[c]
    s1 = shape1[c]
    if s0 < 0 or s1 < 0:
        return
    r0 = shape_role[s0]
    r1 = shape_role[s1]
    sign = wp.float32(0.0)
    sb = wp.int32(-1)
    pl = wp.vec3()
    if r0 == ROLE_BLOCK_GROUND and r1 == ROLE_GROUND:
        sign = 1.0  # contact_f is the force on shape 0's body
        sb = s0
        pl = point0[c]
    elif r1 == ROLE_BLOCK_GROUND and r0 == ROLE_GROUND:
        sign = -1.0
        sb = s1
        pl = point1[c]
    else:
        return
    fv = contact_f[c]
    fx = sign * fv[0]
    fz = sign * fv[2]
    if fx == 0.0 and fz == 0.0:
        return
    b = shape_body[sb]
    w = shape_world[sb]
    X = body_q[b]
    p = wp.transform_point(X, pl)
    v = nearest_vertex(w, block_pose(X), p[0], p[2], verts, nverts)
    wp.atomic_add(env, w, v, wp.vec2d(wp.float64(fx), wp.float64(fz)))


@wp.kernel
def accumulate_soft_contacts(
    count: wp.array[int],
    rigid_offset: int,
    shape: wp.array[int],
    body_pos: wp.array[wp.vec3],
    normal: wp.array[wp.vec3],
    contact_f: wp.array[wp.spatial_vector],
    shape_role: wp.array[wp.int32],
    shape_world: wp.array[wp.int32],
    shape_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    tool: wp.array2d[wp.float64],
):
    """Tool-particle forces on each world's block: force, moment about the CoM, and the
    normal-force weights of the contact centroid."""
    i = wp.tid()
    if i >= count[0]:
        return
    s = shape[i]
    if s < 0:
        return
    if shape_role[s] != ROLE_BLOCK_TOOL:
        return
    fv = contact_f[rigid_offset + i]
    f = wp.vec3(fv[0], fv[1], fv[2])  # force on the block
    if wp.length_sq(f) == 0.0:
        return
    b = shape_body[s]
    w = shape_world[s]
    X = body_q[b]
    p = wp.transform_point(X, body_pos[i])
    com = wp.transform_get_translation(X)
    tau = (p[0] - com[0]) * f[2] - (p[2] - com[2]) * f[0]
    # The normal points out of the block towards the particle; the tool pushes along −n.
    wn = wp.max(-wp.dot(f, normal[i]), 0.0)
    wp.atomic_add(tool, w, 0, wp.float64(f[0]))
    wp.atomic_add(tool, w, 1, wp.float64(f[2]))
    wp.atomic_add(tool, w, 2, wp.float64(tau))
    wp.atomic_add(tool, w, 3, wp.float64(wn))
    wp.atomic_add(tool, w, 4, wp.float64(wn * p[0]))
    wp.atomic_add(tool, w, 5, wp.float64(wn * p[2]))


@wp.kernel
def check_particles(
    particle_q: wp.array[wp.vec3],
    particle_world: wp.array[wp.int32],
    local: wp.array[wp.vec3],
    pose_from: wp.array[wp.vec3],
    pose_delta: wp.array[wp.vec3],
    frozen: wp.array[wp.int32],
    world_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    verts: wp.array2d[wp.vec2],
    nverts: wp.array[int],
    half_depth: wp.array[float],
    max_stretch: float,
    pen: wp.array[float],
    fail: wp.array[wp.int32],
):
    """Per particle: non-finite or runaway positions fail the world; depth into the block."""
    p = wp.tid()
    w = particle_world[p]
    if frozen[w] != 0:
        return
    q = particle_q[p]
    if not (wp.isfinite(q[0]) and wp.isfinite(q[1]) and wp.isfinite(q[2])):
        wp.atomic_cas(fail, w, FAIL_NONE, FAIL_NONFINITE)
        return
    # Distance from where the undeformed tool would put this particle (rigid with the gripper).
    a = pose_from[w] + pose_delta[w]
    lp = local[p]
    g = planar_point(a[0], a[1], a[2], lp[0], lp[2])
    dev = wp.length(wp.vec3(q[0] - g[0], q[1] - lp[1], q[2] - g[1]))
    if dev > max_stretch:
        wp.atomic_cas(fail, w, FAIL_NONE, FAIL_TOOL_STRETCH)
    if wp.abs(q[1]) < half_depth[w]:
        d = polygon_depth(w, block_pose(body_q[world_body[w]]), q[0], q[2], verts, nverts)
        if d > 0.0:
            wp.atomic_max(pen, w, d)


@wp.kernel
def check_blocks(
    world_body: wp.array[wp.int32],
    frozen: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    verts: wp.array2d[wp.vec2],
    nverts: wp.array[int],
    max_speed: float,
    pen: wp.array[float],
    fail: wp.array[wp.int32],
):
    """Per world: non-finite or runaway block state fails the world; ground penetration."""
    w = wp.tid()
    if frozen[w] != 0:
        return
    b = world_body[w]
    X = body_q[b]
    v = body_qd[b]
    ok = wp.int32(1)
    for k in range(7):
        if not wp.isfinite(X[k]):
            ok = 0
    for k in range(6):
        if not wp.isfinite(v[k]):
            ok = 0
    if ok == 0:
        wp.atomic_cas(fail, w, FAIL_NONE, FAIL_NONFINITE)
        return
    if wp.length(wp.vec3(v[0], v[1], v[2])) > max_speed:
        wp.atomic_cas(fail, w, FAIL_NONE, FAIL_BLOCK_RUNAWAY)
    record_ground_depth(w, block_pose(X), verts, nverts, pen)


@wp.kernel
def pack_results(
    world_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    out: wp.array2d[wp.float64],
):
    """Per world: the block's pose and velocity at the period's end into its `PackedRow`
    (`out` (B, PackedRow.WIDTH); the labels are `_device_kernels.pack_labels`')."""
    w = wp.tid()
    b = world_body[w]
    X = body_q[b]
    v = body_qd[b]
    pose = block_pose(X)
    out[w, 0] = wp.float64(pose[0])
    out[w, 1] = wp.float64(pose[1])
    out[w, 2] = wp.float64(pose[2])
    out[w, 3] = wp.float64(v[0])
    out[w, 4] = wp.float64(v[2])
    out[w, 5] = wp.float64(-v[4])  # θ̇ about −y
