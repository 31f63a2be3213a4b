"""The one camera (`sims.camera.Camera`: same pinhole, pose, resolution, point count and
noise) cast on the device for a batch of worlds at once, for backends whose tool surfaces
live on a Warp device (`sim.device = "cuda"`): no surface leaves the device, one cloud array
(B, N, 3) comes back per control period.

Per world, as the host camera does: the pixels covering the projection of the surface's
vertices, one ray through each pixel centre, the nearest hit on the surface's front-facing
triangles (Möller–Trumbore against every triangle of that world: the tool has ~100, so a
brute-force cast beats building and refitting a BVH each period), then N of the hits drawn
without replacement (with replacement where fewer than N) and Gaussian noise of
`camera.noise_std` added. The hits agree with the host camera's to float32 rounding
(tests/test_camera_device.py); the draw and the noise come from Warp's generator seeded by
(run seed, episode, step), so a cloud depends on its episode and step alone, never on the
batch it ran in — but is not the host camera's numpy draw.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import warp as wp

from sims.camera import RAY_EPS, Camera
from sims.config import CameraConfig

_NO_HIT = wp.constant(1.0e30)
_RAY_EPS = wp.constant(RAY_EPS)


@wp.struct
class _Pinhole:
    """The host camera's pinhole on the device: `origin` (m, world frame), `axes` (rows: the
    camera's x, y, z axes in the world frame) and its transpose `axes_t`, `focal` (px) and
    the image `width` × `height` (px), principal point at the image centre."""

    origin: wp.vec3
    axes: wp.mat33
    axes_t: wp.mat33
    focal: float
    width: int
    height: int


@wp.func
def _pixel_ray(cam: _Pinhole, box: wp.array2d(dtype=wp.int32), w: int, k: int) -> wp.vec3:
    """Unit direction (world frame) of the ray through the centre of pixel k of world w's
    box (row-major over the box, as the host camera enumerates them)."""
    bw = box[w, 1] - box[w, 0]
    u = float(box[w, 0] + k % bw) + 0.5
    v = float(box[w, 2] + k // bw) + 0.5
    x = (u - float(cam.width) * 0.5) / cam.focal
    y = (v - float(cam.height) * 0.5) / cam.focal
    return wp.normalize(cam.axes_t * wp.vec3(x, y, 1.0))


@wp.kernel
def _pixel_boxes(
    surface: wp.array2d(dtype=wp.vec3),
    cam: _Pinhole,
    box: wp.array2d(dtype=wp.int32),
):
    """Per world: the pixel box [u0, u1) × [v0, v1) covering its vertices' projection
    (u1 = u0 where a vertex lies behind the camera: nothing is cast)."""
    w = wp.tid()
    # Warp: a variable assigned in a loop must be declared with its type.
    umin, vmin = float(1.0e30), float(1.0e30)  # noqa: UP018
    umax, vmax = float(-1.0e30), float(-1.0e30)  # noqa: UP018
    behind = int(0)  # noqa: UP018, RUF046
    for i in range(surface.shape[1]):
        c = cam.axes * (surface[w, i] - cam.origin)
        if c[2] <= 0.0:
            behind = 1
        else:
            u = c[0] / c[2] * cam.focal + float(cam.width) * 0.5
            v = c[1] / c[2] * cam.focal + float(cam.height) * 0.5
            umin = wp.min(umin, u)
            umax = wp.max(umax, u)
            vmin = wp.min(vmin, v)
            vmax = wp.max(vmax, v)
    u0 = wp.clamp(int(wp.floor(umin)), 0, cam.width)
    u1 = wp.clamp(int(wp.ceil(umax)), 0, cam.width)
    v0 = wp.clamp(int(wp.floor(vmin)), 0, cam.height)
    v1 = wp.clamp(int(wp.ceil(vmax)), 0, cam.height)
    if behind == 1:
        u1 = u0
    box[w, 0] = u0
    box[w, 1] = u1
    box[w, 2] = v0
    box[w, 3] = v1


@wp.kernel
def _cast(
    surface: wp.array2d(dtype=wp.vec3),
    triangles: wp.array2d(dtype=wp.int32),
    box: wp.array2d(dtype=wp.int32),
    cam: _Pinhole,
    depth: wp.array2d(dtype=float),
):
    """Nearest hit distance along each pixel's ray (world w, box pixel k in row-major order
    over the box, as the host camera enumerates them); _NO_HIT for a miss or outside the box."""
    w, k = wp.tid()
    bw = box[w, 1] - box[w, 0]
    bh = box[w, 3] - box[w, 2]
    if k >= bw * bh:
        depth[w, k] = _NO_HIT
        return
    d = _pixel_ray(cam, box, w, k)
    origin = cam.origin
    best = float(_NO_HIT)
    for m in range(triangles.shape[0]):
        a = surface[w, triangles[m, 0]]
        e1 = surface[w, triangles[m, 1]] - a
        e2 = surface[w, triangles[m, 2]] - a
        if wp.dot(wp.cross(e1, e2), a - origin) >= 0.0:
            continue  # faces away: cannot be the nearest hit on a closed outward surface
        p = wp.cross(d, e2)
        det = wp.dot(p, e1)
        if wp.abs(det) <= _RAY_EPS:
            continue
        inv = 1.0 / det
        s = origin - a
        bu = wp.dot(p, s) * inv
        q = wp.cross(s, e1)
        bv = wp.dot(d, q) * inv
        t = wp.dot(q, e2) * inv
        if bu >= 0.0 and bv >= 0.0 and bu + bv <= 1.0 and t > 0.0 and t < best:
            best = t
    depth[w, k] = best


@wp.kernel
def _sample(
    depth: wp.array2d(dtype=float),
    box: wp.array2d(dtype=wp.int32),
    seeds: wp.array(dtype=wp.int32),
    cam: _Pinhole,
    noise_std: float,
    order: wp.array2d(dtype=wp.int32),
    cloud: wp.array2d(dtype=wp.vec3),
    hits: wp.array(dtype=wp.int32),
):
    """Per world: list its hits in pixel order, draw N of them (a partial Fisher–Yates
    shuffle: without replacement when there are ≥ N, else with), add Gaussian noise."""
    w = wp.tid()
    n_hit = int(0)  # noqa: UP018, RUF046
    for k in range(depth.shape[1]):
        if depth[w, k] < _NO_HIT:
            order[w, n_hit] = k
            n_hit += 1
    hits[w] = n_hit
    if n_hit == 0:
        return
    n = cloud.shape[1]
    state = wp.rand_init(seeds[w])
    for j in range(n):
        if n_hit >= n:
            r = j + int(wp.randu(state) % wp.uint32(n_hit - j))
            pick = order[w, r]
            order[w, r] = order[w, j]
            order[w, j] = pick
        else:
            pick = order[w, int(wp.randu(state) % wp.uint32(n_hit))]
        d = _pixel_ray(cam, box, w, pick)
        noise = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state)) * noise_std
        cloud[w, j] = cam.origin + d * depth[w, pick] + noise


def cloud_seeds(seed: int, episodes: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """The device draw's seed (int32) of each cloud (n,): a SplitMix64 hash of (run seed,
    episode index, step), so a cloud never depends on the batch it was cast in."""
    with np.errstate(over="ignore"):
        x = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
        x = x ^ (np.asarray(episodes, np.uint64) * np.uint64(0xBF58476D1CE4E5B9))
        x = x ^ (np.asarray(steps, np.uint64) * np.uint64(0x94D049BB133111EB))
        for shift, mult in ((30, 0xBF58476D1CE4E5B9), (27, 0x94D049BB133111EB)):
            x = (x ^ (x >> np.uint64(shift))) * np.uint64(mult)
        x = x ^ (x >> np.uint64(31))
    return (x & np.uint64(0x7FFFFFFF)).astype(np.int32)


class DeviceCamera:
    """`sims.camera.Camera` for B worlds on a Warp device. `capture(surface, seeds)` takes
    the worlds' tool surfaces (B, S) wp.vec3 on `device` (`Backend.surface_device()`) and one
    int32 seed per world (`cloud_seeds`, (B,)); returns the clouds (B, N, 3) float32 and the
    hit counts (B,) int (0: the camera saw none of that world's tool), copied to the host
    in one transfer each."""

    on_device = True

    def __init__(self, cfg: CameraConfig, triangles: np.ndarray, device: str):
        self.cfg, self.device = cfg, device
        host = Camera(cfg)  # the one pinhole: origin, axes and focal length
        self.pinhole = _Pinhole()
        self.pinhole.origin = wp.vec3(*host.origin.astype(np.float32))
        self.pinhole.axes = wp.mat33(*host.axes.astype(np.float32).ravel())
        self.pinhole.axes_t = wp.mat33(*host.axes.T.astype(np.float32).ravel())
        self.pinhole.focal = float(host.focal)
        self.pinhole.width, self.pinhole.height = cfg.width, cfg.height
        self.triangles = wp.array(np.asarray(triangles, np.int32), dtype=wp.int32, device=device)
        self._buffers: dict[int, Any] = {}
        self._seconds = 0.0

    def take_seconds(self) -> float:
        """Wall seconds spent in `capture` since the last call (cast, draw, copies)."""
        s, self._seconds = self._seconds, 0.0
        return s

    def _alloc(self, b: int) -> Any:
        if b not in self._buffers:
            c, dev = self.cfg, self.device
            px = c.width * c.height
            self._buffers[b] = (
                wp.zeros((b, 4), dtype=wp.int32, device=dev),
                wp.zeros((b, px), dtype=float, device=dev),
                wp.zeros((b, px), dtype=wp.int32, device=dev),
                wp.zeros((b, c.points), dtype=wp.vec3, device=dev),
                wp.zeros(b, dtype=wp.int32, device=dev),
            )
        return self._buffers[b]

    def _cast_all(self, surface: Any) -> tuple[Any, ...]:
        """Pixel boxes and per-pixel hit distances of every world (on the device)."""
        c, dev = self.cfg, self.device
        b = surface.shape[0]
        bufs = self._alloc(b)
        box, depth = bufs[0], bufs[1]
        wp.launch(_pixel_boxes, b, inputs=[surface, self.pinhole], outputs=[box], device=dev)
        wp.launch(
            _cast,
            (b, c.width * c.height),
            inputs=[surface, self.triangles, box, self.pinhole],
            outputs=[depth],
            device=dev,
        )
        return bufs

    def capture(self, surface: Any, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t0 = time.perf_counter()
        box, depth, order, cloud, hits = self._cast_all(surface)
        seeds_d = wp.array(np.asarray(seeds, np.int32), dtype=wp.int32, device=self.device)
        wp.launch(
            _sample,
            surface.shape[0],
            inputs=[depth, box, seeds_d, self.pinhole, self.cfg.noise_std],
            outputs=[order, cloud, hits],
            device=self.device,
        )
        out = cloud.numpy().reshape(surface.shape[0], -1, 3), hits.numpy()
        self._seconds += time.perf_counter() - t0
        return out

    def depth_hits(self, surface: Any) -> list[np.ndarray]:
        """Every world's hits (H_w, 3) in the host camera's pixel order, float64 on the host
        (no draw, no noise): for checks against `Camera.depth_hits`."""
        c = self.cfg
        box, depth, *_ = self._cast_all(surface)
        boxes, t = box.numpy(), depth.numpy().astype(float)
        host = Camera(c)
        out = []
        for w in range(len(boxes)):
            u0, u1, v0, v1 = boxes[w]
            bw = max(u1 - u0, 1)
            k = np.flatnonzero(t[w, : (u1 - u0) * (v1 - v0)] < _NO_HIT)
            uu, vv = u0 + k % bw + 0.5, v0 + k // bw + 0.5
            pixel = [(uu - c.width / 2) / host.focal, (vv - c.height / 2) / host.focal]
            d = np.stack([*pixel, np.ones(len(k))], -1) @ host.axes
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            out.append(host.origin + d * t[w, k, None])
        return out
