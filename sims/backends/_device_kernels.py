"""Warp code both device backends share (Newton VBD `_warp_kernels`, MuJoCo Warp
`_mujoco_warp_kernels`): the per-world arrays (`WorldArrays`, one struct every kernel takes),
the block polygon's geometry, the tool-contact sums, the packed per-world row and the surface
gather. Each backend's own kernels read its simulator's state and reduce its contacts into
the accumulators of `WorldArrays`.

Conventions (world frame, SI): x along the table, z up, y depth. A planar pose is (x, z, θ),
θ counter-clockwise seen with x right and z up. Planar moments are τ = rx·fz − rz·fx.
A block polygon is world w's row of `WorldArrays.verts` (B, MAX_VERTS) wp.vec2, block frame,
m, counter-clockwise, its first `nverts[w]` entries used.
"""

from __future__ import annotations

import warp as wp

from sims.scene import MAX_VERTICES

MAX_VERTS = MAX_VERTICES
TOOL_FIELDS = 6
"""Columns of a world's tool accumulator: fx, fz (N), τ about the CoM (N·m) summed over the
period's substeps; Σ w_n, Σ w_n·px, Σ w_n·pz of the tool–block normal forces (centroid)."""
FAIL_NONE = 0
"""Failure code of a world still going; each backend numbers its failures from 1."""


class PackedRow:
    """Columns of the per-world row a device backend's `pack_results` kernel writes each
    control period (float64): block pose x, z (m), θ (rad); velocity ẋ, ż (m/s), θ̇ (rad/s);
    env force per vertex (MAX_VERTICES × (fx, fz), N) and tool wrench (fx, fz N, τ N·m), both
    means over the period; the tool contact's Σ normal weight and Σ weight·(px, pz); deepest
    penetration (m); failure code."""

    POSE = slice(0, 3)
    VELOCITY = slice(3, 6)
    ENV = slice(6, 6 + 2 * MAX_VERTICES)
    WRENCH = slice(16, 19)
    WEIGHT = 19
    CENTROID = slice(20, 22)
    PENETRATION = 22
    FAILURE = 23
    WIDTH = 24


_ROW_ENV = wp.constant(PackedRow.ENV.start)
_ROW_WRENCH = wp.constant(PackedRow.WRENCH.start)
_ROW_WEIGHT = wp.constant(PackedRow.WEIGHT)
_ROW_PENETRATION = wp.constant(PackedRow.PENETRATION)
_ROW_FAILURE = wp.constant(PackedRow.FAILURE)


@wp.struct
class WorldArrays:
    """The per-world arrays of a device batch, on its Warp device, in one struct that the
    backends' kernels take whole: B worlds, V = MAX_VERTICES polygon vertices, S tool surface
    vertices, W the backend's packed-row width (world frame, SI units; a planar pose is x,
    z (m), θ (rad)). The kernels read the inputs, sum the period's labels into the
    accumulators (env, tool_acc, pen, fail) and pack them into `out`; `surf_out` is gathered
    through `surface`. Built by `sims.backends.device_batch.allocate_worlds`."""

    nverts: wp.array[int]
    """(B,) int: each block's polygon vertex count (≤ V)."""
    verts: wp.array2d[wp.vec2]
    """(B, V) wp.vec2, m: the block polygon (x, z) in the block frame, zeros past nverts."""
    half_depth: wp.array[float]
    """(B,) float32, m: half each block's extent along y."""
    pose_from: wp.array[wp.vec3]
    """(B,) wp.vec3: each gripper's planar pose at the period's start (float32)."""
    pose_delta: wp.array[wp.vec3]
    """(B,) wp.vec3: each gripper's planar delta over the period."""
    frozen: wp.array[wp.int32]
    """(B,) int32: 1 where the world is held still (finished or failed)."""
    env: wp.array2d[wp.vec2d]
    """(B, V) wp.vec2d, N: ground force on the block per polygon vertex (the nearest one),
    summed over the period's substeps."""
    tool_acc: wp.array2d[wp.float64]
    """(B, TOOL_FIELDS) float64: the tool's force fx, fz (N) and moment τ about the block's
    CoM (N·m) on the block, summed over the substeps; then Σ w_n (N), Σ w_n·px, Σ w_n·pz
    (N·m) of the tool–block normal forces w_n (the contact centroid)."""
    pen: wp.array[float]
    """(B,) float32, m: the deepest tool–block or block–ground penetration of the period
    (`sims.tool.penetration_depth`)."""
    fail: wp.array[wp.int32]
    """(B,) int32: the first failure code seen (FAIL_NONE: the world goes on)."""
    out: wp.array2d[wp.float64]
    """(B, W) float64: the period's packed row (`PackedRow` columns, then the backend's)."""
    surface: wp.array[wp.int32]
    """(S,) int32: each tool surface vertex's index into a world's positions."""
    surf_out: wp.array2d[wp.vec3]
    """(B, S) wp.vec3, m: the tool surfaces at the period's end, `Tool.surface_nodes` order."""


@wp.func
def planar_point(x: float, z: float, th: float, lx: float, lz: float) -> wp.vec2:
    """World (x, z) of the body-frame point (lx, lz) of a body at planar pose (x, z, θ)."""
    c = wp.cos(th)
    s = wp.sin(th)
    return wp.vec2(x + c * lx - s * lz, z + s * lx + c * lz)


@wp.func
def nearest_vertex(
    w: int, pose: wp.vec3, px: float, pz: float, verts: wp.array2d[wp.vec2], nverts: wp.array[int]
) -> int:
    """Index of world w's block vertex nearest the world point (px, pz), block at `pose`."""
    best = wp.int32(0)
    best_d = wp.float32(1.0e30)
    for v in range(nverts[w]):
        lv = verts[w, v]
        q = planar_point(pose[0], pose[1], pose[2], lv[0], lv[1])
        d = (q[0] - px) * (q[0] - px) + (q[1] - pz) * (q[1] - pz)
        if d < best_d:
            best_d = d
            best = v
    return best


@wp.func
def polygon_depth(
    w: int, pose: wp.vec3, px: float, pz: float, verts: wp.array2d[wp.vec2], nverts: wp.array[int]
) -> float:
    """Depth (m, > 0 inside) of a point in world w's block polygon (convex, counter-clockwise)."""
    c = wp.cos(pose[2])
    s = wp.sin(pose[2])
    # The point in the block frame.
    dx = px - pose[0]
    dz = pz - pose[1]
    lx = c * dx + s * dz
    lz = -s * dx + c * dz
    n = nverts[w]
    depth = wp.float32(1.0e30)
    for v in range(n):
        a = verts[w, v]
        b = verts[w, (v + 1) % n]
        ex = b[0] - a[0]
        ez = b[1] - a[1]
        ln = wp.sqrt(ex * ex + ez * ez)
        # Inward normal of a counter-clockwise edge: (−ez, ex) / |e|.
        d = (-(ez) * (lx - a[0]) + ex * (lz - a[1])) / ln
        depth = wp.min(depth, d)
    return depth


@wp.func
def record_ground_depth(
    w: int, pose: wp.vec3, verts: wp.array2d[wp.vec2], nverts: wp.array[int], pen: wp.array[float]
):
    """pen[w] = max(pen[w], depth of world w's lowest block vertex below the ground z = 0)."""
    lowest = wp.float32(1.0e30)
    for k in range(nverts[w]):
        lv = verts[w, k]
        q = planar_point(pose[0], pose[1], pose[2], lv[0], lv[1])
        lowest = wp.min(lowest, q[1])
    if lowest < 0.0:
        wp.atomic_max(pen, w, -lowest)


@wp.func
def record_tool_depth(
    w: int,
    pose: wp.vec3,
    q: wp.vec3,
    verts: wp.array2d[wp.vec2],
    nverts: wp.array[int],
    pen: wp.array[float],
):
    """pen[w] = max(pen[w], depth of the tool point q (m, world frame) inside world w's block
    polygon at `pose`); the caller tests that q lies within the prism's depth."""
    d = polygon_depth(w, pose, q[0], q[2], verts, nverts)
    if d > 0.0:
        wp.atomic_max(pen, w, d)


@wp.func
def add_tool_force(
    tool: wp.array2d[wp.float64], w: int, fx: float, fz: float, p: wp.vec3, com: wp.vec3
):
    """Sum a tool contact's force (fx, fz) on the block (N), applied at the world point p (m),
    into world w's tool accumulator: fx, fz and its moment τ = rx·fz − rz·fx about the block's
    CoM `com` (N·m) into columns 0, 1, 2."""
    tau = (p[0] - com[0]) * fz - (p[2] - com[2]) * fx
    wp.atomic_add(tool, w, 0, wp.float64(fx))
    wp.atomic_add(tool, w, 1, wp.float64(fz))
    wp.atomic_add(tool, w, 2, wp.float64(tau))


@wp.func
def add_centroid_weight(acc: wp.array2d[wp.float64], w: int, col: int, wn: float, p: wp.vec3):
    """Sum a tool contact's normal force w_n (N) at the world point p (m) into the centroid
    weights of world w: w_n, w_n·px, w_n·pz into columns col, col + 1, col + 2 of `acc`."""
    wp.atomic_add(acc, w, col, wp.float64(wn))
    wp.atomic_add(acc, w, col + 1, wp.float64(wn * p[0]))
    wp.atomic_add(acc, w, col + 2, wp.float64(wn * p[2]))


@wp.kernel
def pack_labels(worlds: WorldArrays, inv_n: float):
    """Per world: the period's labels into its `PackedRow` in `worlds.out` (B, W): the env
    force and tool wrench sums times `inv_n` (1 / substeps: means over the period), the
    centroid weights as summed, the penetration and the failure code. The pose and velocity
    columns are the backend's `pack_results`."""
    w = wp.tid()
    out = worlds.out
    tool = worlds.tool_acc
    s = wp.float64(inv_n)
    for k in range(MAX_VERTS):
        e = worlds.env[w, k]
        out[w, _ROW_ENV + 2 * k] = e[0] * s
        out[w, _ROW_ENV + 1 + 2 * k] = e[1] * s
    for k in range(3):
        out[w, _ROW_WRENCH + k] = tool[w, k] * s
        out[w, _ROW_WEIGHT + k] = tool[w, 3 + k]
    out[w, _ROW_PENETRATION] = wp.float64(worlds.pen[w])
    out[w, _ROW_FAILURE] = wp.float64(worlds.fail[w])


@wp.kernel
def gather_surface(worlds: WorldArrays, positions: wp.array2d[wp.vec3]):
    """Each world's tool surface vertices, (B, S): worlds.surf_out[w, k] = positions[w,
    worlds.surface[k]], in `sims.tool.Tool.surface_nodes` order (positions (B, N) m, world
    frame)."""
    w, k = wp.tid()
    worlds.surf_out[w, k] = positions[w, worlds.surface[k]]
