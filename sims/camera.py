"""The one camera: a pinhole that ray-casts the deformed tool surface handed over by a
backend, keeps the nearest hit per pixel, subsamples a fixed number of points and adds
Gaussian noise. Every backend is seen through it, so a cross-simulator gap in the clouds is
a physics gap, not a renderer gap. Only the (segmented) tool is cast: the block does not
occlude it, as with a segmentation mask of the tool.
"""

from __future__ import annotations

import numpy as np

from sims.config import CameraConfig

RAY_EPS = 1e-12


class CameraMissError(RuntimeError):
    """The camera saw none of the tool surface."""


class Camera:
    """Pinhole at `cfg.position` looking at `cfg.target`, z up; images `width`×`height`."""

    def __init__(self, cfg: CameraConfig):
        self.cfg = cfg
        self.origin = np.asarray(cfg.position, float)
        forward = np.asarray(cfg.target, float) - self.origin
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        self.axes = np.stack([right, up, forward])  # rows: camera x, y, z in world
        self.focal = 0.5 * cfg.width / np.tan(np.deg2rad(cfg.fov_deg) / 2)

    def _pixel_rays(self, vertices: np.ndarray) -> np.ndarray:
        """Unit ray directions (R, 3) through the pixels covering the surface's projection."""
        c = self.cfg
        cam = (vertices - self.origin) @ self.axes.T
        if np.any(cam[:, 2] <= 0):
            raise CameraMissError("tool surface is behind the camera")
        u = cam[:, 0] / cam[:, 2] * self.focal + c.width / 2
        v = cam[:, 1] / cam[:, 2] * self.focal + c.height / 2
        u0, u1 = np.clip([np.floor(u.min()), np.ceil(u.max())], 0, c.width).astype(int)
        v0, v1 = np.clip([np.floor(v.min()), np.ceil(v.max())], 0, c.height).astype(int)
        uu, vv = np.meshgrid(np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
        d = (
            np.stack(
                [
                    (uu.ravel() - c.width / 2) / self.focal,
                    (vv.ravel() - c.height / 2) / self.focal,
                    np.ones(uu.size),
                ],
                -1,
            )
            @ self.axes
        )
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def depth_hits(self, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """Nearest surface hit per pixel ray (H, 3), world frame (Möller–Trumbore)."""
        dirs = self._pixel_rays(vertices)
        a, b, cc = (vertices[triangles[:, i]] for i in range(3))
        # A ray from outside a closed outward surface first hits a triangle facing it: the
        # triangles facing away cannot give the nearest hit, and half the work goes.
        front = np.einsum("mk,mk->m", np.cross(b - a, cc - a), a - self.origin) < 0
        a, b, cc = a[front], b[front], cc[front]
        e1, e2 = b - a, cc - a
        p = np.cross(dirs[:, None, :], e2[None])  # (R, M, 3)
        det = np.einsum("rmk,mk->rm", p, e1)
        ok = np.abs(det) > RAY_EPS
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = self.origin - a  # (M, 3)
        u = np.einsum("rmk,mk->rm", p, s) * inv
        q = np.cross(s, e1)  # (M, 3)
        v = np.einsum("rk,mk->rm", dirs, q) * inv
        t = np.einsum("mk,mk->m", q, e2)[None] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        tmin = t.min(1)
        seen = np.isfinite(tmin)
        return self.origin + dirs[seen] * tmin[seen, None]

    def capture(
        self, vertices: np.ndarray, triangles: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """Partial cloud (N, 3) float32 of the surface: hits subsampled to N, plus noise."""
        hits = self.depth_hits(np.asarray(vertices, float), np.asarray(triangles, int))
        if len(hits) == 0:
            raise CameraMissError("camera saw no part of the tool (check camera.position/target)")
        n = self.cfg.points
        idx = rng.choice(len(hits), n, replace=len(hits) < n)
        cloud = hits[idx] + rng.normal(0.0, self.cfg.noise_std, (n, 3))
        return cloud.astype(np.float32)


def box_surface(
    center: np.ndarray, size: float, theta: float = 0.0, depth: float | None = None, cells: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated surface of an undeformed tool cube (for tests and first frames):
    vertices (n, 3), outward triangles (m, 3); rotated by θ in the x–z plane."""
    import trimesh

    depth = size if depth is None else depth
    mesh = trimesh.creation.box(extents=(size, depth, size))
    for _ in range(max(cells - 1, 0).bit_length()):
        mesh = mesh.subdivide()
    c, s = np.cos(theta), np.sin(theta)
    r = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    return mesh.vertices @ r.T + np.asarray(center, float), np.asarray(mesh.faces)
