"""Warp kernels of the Warp/Newton backend: the kinematic gripper, frozen worlds, and the
per-world contact reductions that turn the solver's contact forces into labels on the device
(the geometry, the packed row and the surface gather are `_device_kernels`).

Conventions (world frame, SI): x along the table, z up, y depth. A planar pose is (x, z, θ),
θ counter-clockwise seen with x right and z up, so a body rotated by θ has the 3D rotation
−θ about +y. Planar moments are τ = rx·fz − rz·fx (= −(r × f)_y).

Every kernel takes the batch's `WorldArrays` (`_device_kernels`; shapes and units there) first;
its accumulators env, tool_acc and pen are summed over the substeps of a control period; w_n,
the centroid's weight, is the normal force of each tool–block contact.
"""

from __future__ import annotations

import warp as wp

from sims.backends._device_kernels import (
    FAIL_NONE,
    WorldArrays,
    add_centroid_weight,
    add_tool_force,
    nearest_vertex,
    planar_point,
    record_ground_depth,
    record_tool_depth,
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


@wp.func
def gripper_point(a: wp.vec3, d: wp.vec3, frac: float, lp: wp.vec3) -> wp.vec3:
    """World position of gripper-frame point `lp` at fraction `frac` of the linear path from
    pose `a` by `d` (planar poses x, z, θ; y is carried through)."""
    g = planar_point(a[0] + frac * d[0], a[1] + frac * d[1], a[2] + frac * d[2], lp[0], lp[2])
    return wp.vec3(g[0], lp[1], g[1])


@wp.kernel
def drive_particles(
    worlds: WorldArrays,
    particle_world: wp.array[wp.int32],
    pinned: wp.array[wp.int32],
    local: wp.array[wp.vec3],
    frozen_q: wp.array[wp.vec3],
    counter: wp.array[wp.int32],
    gravity: wp.array[wp.vec3],
    dt: float,
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
):
    """Held particles follow the gripper's linear path through the solver's substep: placed
    where substep k of n starts (fraction k/n of `pose_delta`, counter = [k, n]) with the
    velocity that carries them, under their world's gravity, to where it ends ((k + 1)/n).
    They are heavy (not kinematic, see warp_fem.HELD_PARTICLE_MASS), so VBD integrates them
    itself and its damping term sees the grip move within the substep; the elastic forces of
    the ~3 g tool move them < 1 µm off the path, and the next substep puts them back on it.

    `local` holds each particle's rest position in the gripper frame. A frozen world's
    particles are held at `frozen_q` with zero velocity."""
    p = wp.tid()
    w = particle_world[p]
    if worlds.frozen[w] != 0:
        particle_q[p] = frozen_q[p]
        particle_qd[p] = wp.vec3(0.0)
        return
    if pinned[p] == 0:
        return
    n = float(counter[1])
    a = worlds.pose_from[w]
    d = worlds.pose_delta[w]
    start = gripper_point(a, d, float(counter[0]) / n, local[p])
    end = gripper_point(a, d, float(counter[0] + 1) / n, local[p])
    particle_q[p] = start
    particle_qd[p] = (end - start) / dt - gravity[w] * dt


@wp.kernel
def freeze_bodies(
    worlds: WorldArrays,
    world_body: wp.array[wp.int32],
    frozen_body_q: wp.array[wp.transform],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
):
    """Per world: a frozen world's block held at `frozen_body_q`, at rest."""
    w = wp.tid()
    if worlds.frozen[w] != 0:
        b = world_body[w]
        body_q[b] = frozen_body_q[w]
        body_qd[b] = wp.spatial_vector()


@wp.func
def block_pose(q: wp.transform) -> wp.vec3:
    """Planar pose (x, z, θ) of a body transform (θ from the rotated body x axis)."""
    ex = wp.quat_rotate(wp.transform_get_rotation(q), wp.vec3(1.0, 0.0, 0.0))
    p = wp.transform_get_translation(q)
    return wp.vec3(p[0], p[2], wp.atan2(ex[2], ex[0]))


@wp.struct
class ContactShapes:
    """What both contact reductions read besides the contacts themselves: the solver's contact
    forces (N, on shape 0's body; the rigid contacts' rows, then the soft contacts'), each
    shape's role (ROLE_*), world and body, and the bodies' transforms after the substep."""

    contact_f: wp.array[wp.spatial_vector]
    shape_role: wp.array[wp.int32]
    shape_world: wp.array[wp.int32]
    shape_body: wp.array[wp.int32]
    body_q: wp.array[wp.transform]


@wp.kernel
def accumulate_rigid_contacts(
    worlds: WorldArrays,
    shapes: ContactShapes,
    count: wp.array[int],
    shape0: wp.array[int],
    shape1: wp.array[int],
    point0: wp.array[wp.vec3],
    point1: wp.array[wp.vec3],
):
    """Ground forces on each world's block, summed onto the nearest polygon vertex (x–z)."""
    c = wp.tid()
    if c >= count[0]:
        return
    s0 = shape0[c]
    s1 = shape1[c]
    if s0 < 0 or s1 < 0:
        return
    r0 = shapes.shape_role[s0]
    r1 = shapes.shape_role[s1]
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
    fv = shapes.contact_f[c]
    fx = sign * fv[0]
    fz = sign * fv[2]
    if fx == 0.0 and fz == 0.0:
        return
    w = shapes.shape_world[sb]
    X = shapes.body_q[shapes.shape_body[sb]]
    p = wp.transform_point(X, pl)
    v = nearest_vertex(w, block_pose(X), p[0], p[2], worlds.verts, worlds.nverts)
    wp.atomic_add(worlds.env, w, v, wp.vec2d(wp.float64(fx), wp.float64(fz)))


@wp.kernel
def accumulate_soft_contacts(
    worlds: WorldArrays,
    shapes: ContactShapes,
    count: wp.array[int],
    rigid_offset: int,
    shape: wp.array[int],
    body_pos: wp.array[wp.vec3],
    normal: wp.array[wp.vec3],
):
    """Tool-particle forces on each world's block: force, moment about the CoM, and the
    normal-force weights of the contact centroid."""
    i = wp.tid()
    if i >= count[0]:
        return
    s = shape[i]
    if s < 0:
        return
    if shapes.shape_role[s] != ROLE_BLOCK_TOOL:
        return
    fv = shapes.contact_f[rigid_offset + i]
    f = wp.vec3(fv[0], fv[1], fv[2])  # force on the block
    if wp.length_sq(f) == 0.0:
        return
    w = shapes.shape_world[s]
    X = shapes.body_q[shapes.shape_body[s]]
    p = wp.transform_point(X, body_pos[i])
    add_tool_force(worlds.tool_acc, w, f[0], f[2], p, wp.transform_get_translation(X))
    # The normal points out of the block towards the particle; the tool pushes along −n.
    wn = wp.max(-wp.dot(f, normal[i]), 0.0)
    add_centroid_weight(worlds.tool_acc, w, 3, wn, p)


@wp.kernel
def check_particles(
    worlds: WorldArrays,
    particle_q: wp.array[wp.vec3],
    particle_world: wp.array[wp.int32],
    local: wp.array[wp.vec3],
    world_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    max_stretch: float,
):
    """Per particle: non-finite or runaway positions fail the world; depth into the block."""
    p = wp.tid()
    w = particle_world[p]
    if worlds.frozen[w] != 0:
        return
    q = particle_q[p]
    if not (wp.isfinite(q[0]) and wp.isfinite(q[1]) and wp.isfinite(q[2])):
        wp.atomic_cas(worlds.fail, w, FAIL_NONE, FAIL_NONFINITE)
        return
    # Distance from where the undeformed tool would put this particle (rigid with the gripper)
    # at the period's end.
    rigid = gripper_point(worlds.pose_from[w], worlds.pose_delta[w], 1.0, local[p])
    if wp.length(q - rigid) > max_stretch:
        wp.atomic_cas(worlds.fail, w, FAIL_NONE, FAIL_TOOL_STRETCH)
    if wp.abs(q[1]) < worlds.half_depth[w]:
        pose = block_pose(body_q[world_body[w]])
        record_tool_depth(w, pose, q, worlds.verts, worlds.nverts, worlds.pen)


@wp.kernel
def check_blocks(
    worlds: WorldArrays,
    world_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
    max_speed: float,
):
    """Per world: non-finite or runaway block state fails the world; ground penetration."""
    w = wp.tid()
    if worlds.frozen[w] != 0:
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
        wp.atomic_cas(worlds.fail, w, FAIL_NONE, FAIL_NONFINITE)
        return
    if wp.length(wp.vec3(v[0], v[1], v[2])) > max_speed:
        wp.atomic_cas(worlds.fail, w, FAIL_NONE, FAIL_BLOCK_RUNAWAY)
    record_ground_depth(w, block_pose(X), worlds.verts, worlds.nverts, worlds.pen)


@wp.kernel
def pack_results(
    worlds: WorldArrays,
    world_body: wp.array[wp.int32],
    body_q: wp.array[wp.transform],
    body_qd: wp.array[wp.spatial_vector],
):
    """Per world: the block's pose and velocity at the period's end into its `PackedRow`
    (`worlds.out` (B, PackedRow.WIDTH); the labels are `_device_kernels.pack_labels`')."""
    w = wp.tid()
    out = worlds.out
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
