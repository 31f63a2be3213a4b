"""The one camera: a pinhole that ray-casts the deformed tool surface handed over by a
backend, keeps the nearest hit per pixel, subsamples a fixed number of points and adds
Gaussian noise. Every backend is seen through it, so a cross-simulator gap in the clouds is
a physics gap, not a renderer gap. Only the (segmented) tool is cast: the block does not
occlude it, as with a segmentation mask of the tool.
"""

from __future__ import annotations

import numpy as np

from sims.config import CameraConfig
from sims.frames import cross3

RAY_EPS = 1e-12
"""Möller–Trumbore: a ray this parallel to a triangle (|det| ≤ RAY_EPS) misses it."""
PIXEL_MARGIN = 1e-3
"""pixels: how far beyond a triangle's projected box its candidate pixel centres may lie, so
that rounding in the projection (~1e-12 px) never drops a ray the exact test would hit."""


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
        self.rays = self._pixel_rays((0, cfg.width, 0, cfg.height)).reshape(
            cfg.height, cfg.width, 3
        )  # (H, W, 3) unit ray through each pixel centre, world frame

    def _project(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v), each (n,), of points (n, 3) in front of the camera."""
        cam = (vertices - self.origin) @ self.axes.T
        if np.any(cam[:, 2] <= 0):
            raise CameraMissError("tool surface is behind the camera")
        u = cam[:, 0] / cam[:, 2] * self.focal + self.cfg.width / 2
        v = cam[:, 1] / cam[:, 2] * self.focal + self.cfg.height / 2
        return u, v

    def _pixel_rays(self, box: tuple[int, int, int, int]) -> np.ndarray:
        """Unit ray directions (R, 3) through the pixels of box (u0, u1, v0, v1), row by row."""
        c = self.cfg
        u0, u1, v0, v1 = box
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
        """Nearest surface hit per pixel ray (H, 3), world frame, in pixel order (row by row
        over the box of the surface's projection).

        Each ray is tested (Möller–Trumbore) only against the front-facing triangles whose
        projected box, widened by PIXEL_MARGIN, holds its pixel centre — the same hits and
        distances as testing every ray against every triangle, at a fraction of the pairs."""
        c = self.cfg
        u, v = self._project(vertices)
        u0, u1 = np.clip([np.floor(u.min()), np.ceil(u.max())], 0, c.width).astype(int)
        v0, v1 = np.clip([np.floor(v.min()), np.ceil(v.max())], 0, c.height).astype(int)
        dirs = self.rays[v0:v1, u0:u1].reshape(-1, 3)  # the box's rays, row by row
        a, b, cc = (vertices[triangles[:, i]] for i in range(3))
        # A ray from outside a closed outward surface first hits a triangle facing it: the
        # triangles facing away cannot give the nearest hit.
        front = np.einsum("mk,mk->m", cross3(b - a, cc - a), a - self.origin) < 0
        tri = triangles[front]
        a, b, cc = a[front], b[front], cc[front]
        # Candidate pixels of each triangle: centres k + 0.5 inside its widened box.
        tu, tv = u[tri], v[tri]
        lo_u = np.maximum(np.ceil(tu.min(1) - 0.5 - PIXEL_MARGIN), u0).astype(int)
        hi_u = np.minimum(np.floor(tu.max(1) - 0.5 + PIXEL_MARGIN), u1 - 1).astype(int)
        lo_v = np.maximum(np.ceil(tv.min(1) - 0.5 - PIXEL_MARGIN), v0).astype(int)
        hi_v = np.minimum(np.floor(tv.max(1) - 0.5 + PIXEL_MARGIN), v1 - 1).astype(int)
        nu, nv = np.maximum(hi_u - lo_u + 1, 0), np.maximum(hi_v - lo_v + 1, 0)
        count = nu * nv
        m = np.repeat(np.arange(len(tri)), count)  # triangle of each pair
        k = np.arange(len(m)) - np.repeat(np.cumsum(count) - count, count)  # pair within it
        pu, pv = lo_u[m] + k % nu[m], lo_v[m] + k // nu[m]
        r = (pv - v0) * (u1 - u0) + (pu - u0)  # ray of each pair
        e1, e2 = b - a, cc - a
        s = self.origin - a  # (M, 3)
        q = cross3(s, e1)  # (M, 3)
        d = dirs[r]
        p = cross3(d, e2[m])  # (P, 3)
        det = np.einsum("pk,pk->p", p, e1[m])
        ok = np.abs(det) > RAY_EPS
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        uu = np.einsum("pk,pk->p", p, s[m]) * inv
        vv = np.einsum("pk,pk->p", d, q[m]) * inv
        t = np.einsum("mk,mk->m", q, e2)[m] * inv
        hit = ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t > 0)
        tmin = np.full(len(dirs), np.inf)
        np.minimum.at(tmin, r[hit], t[hit])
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
