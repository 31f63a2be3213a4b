"""Warp code both device backends share (Newton VBD `_warp_kernels`, MuJoCo Warp
`_mujoco_warp_kernels`): the block polygon's geometry, the packed per-world row and the
surface gather. Each backend's own kernels read its simulator's state and reduce its contacts
into the accumulators of `sims.backends.device_batch.WorldArrays`.

Conventions (world frame, SI): x along the table, z up, y depth. A planar pose is (x, z, θ),
θ counter-clockwise seen with x right and z up. Planar moments are τ = rx·fz − rz·fx.
A block polygon is world w's row of `verts` (B, MAX_VERTS) wp.vec2, block frame, m,
counter-clockwise, its first `nverts[w]` entries used.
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


@wp.kernel
def pack_labels(
    env: wp.array2d[wp.vec2d],
    tool: wp.array2d[wp.float64],
    pen: wp.array[float],
    fail: wp.array[wp.int32],
    inv_n: float,
    out: wp.array2d[wp.float64],
):
    """Per world: the period's labels into its `PackedRow` in `out` (B, W): the env force and
    tool wrench sums times `inv_n` (1 / substeps: means over the period), the centroid
    weights as summed, the penetration and the failure code. The pose and velocity columns
    are the backend's `pack_results`."""
    w = wp.tid()
    s = wp.float64(inv_n)
    for k in range(MAX_VERTS):
        e = env[w, k]
        out[w, _ROW_ENV + 2 * k] = e[0] * s
        out[w, _ROW_ENV + 1 + 2 * k] = e[1] * s
    for k in range(3):
        out[w, _ROW_WRENCH + k] = tool[w, k] * s
        out[w, _ROW_WEIGHT + k] = tool[w, 3 + k]
    out[w, _ROW_PENETRATION] = wp.float64(pen[w])
    out[w, _ROW_FAILURE] = wp.float64(fail[w])


@wp.kernel
def gather_surface(
    positions: wp.array2d[wp.vec3],
    surface: wp.array[wp.int32],
    out: wp.array2d[wp.vec3],
):
    """Each world's tool surface vertices, (B, S): out[w, k] = positions[w, surface[k]], in
    `sims.tool.Tool.surface_nodes` order (positions (B, N) m, world frame)."""
    w, k = wp.tid()
    out[w, k] = positions[w, surface[k]]
