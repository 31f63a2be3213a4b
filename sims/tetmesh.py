"""Tetrahedral mesh of the tool cube, simulator-independent.

The cube of edge `size` is cut into `cells`³ hexahedra, each split into 6 tetrahedra along
its main diagonal (Kuhn/Freudenthal: conforming across cells). Coordinates are in the
gripper frame: x ∈ [−a/2, a/2], y ∈ [−a/2, a/2] (depth), z ∈ [−a, 0] (the gripped top
face is z = 0; the free face z = −a meets the block).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations
from pathlib import Path

import numpy as np


class MeshError(ValueError):
    """A tool mesh that cannot be built (bad size or resolution, degenerate elements)."""


@dataclass(frozen=True)
class TetMesh:
    """vertices (n, 3) m; tets (m, 4) int with positive signed volume;
    surface (k, 3) int outward boundary triangles into `vertices`."""

    vertices: np.ndarray
    tets: np.ndarray
    surface: np.ndarray

    @property
    def volume(self) -> float:
        return float(tet_volumes(self.vertices, self.tets).sum())

    def surface_submesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(indices (s,) of the surface vertices, triangles (k, 3) into those indices)."""
        used = np.unique(self.surface)
        remap = np.full(len(self.vertices), -1)
        remap[used] = np.arange(len(used))
        return used, remap[self.surface]


def tet_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes (m,) of tetrahedra (a, b, c, d): ((b−a) × (c−a)) · (d−a) / 6."""
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def cube_tet_mesh(size: float, cells: int) -> TetMesh:
    """Tet mesh (6 tets per hex cell) of the tool cube in the gripper frame (see module doc)."""
    if not (np.isfinite(size) and size > 0):
        raise MeshError(f"tool size must be positive, got {size}")
    if not (isinstance(cells, int | np.integer) and 1 <= cells <= 64):
        raise MeshError(f"tool cells per edge must be an integer in [1, 64], got {cells}")
    n = int(cells) + 1
    g = np.linspace(0.0, size, n)
    ii, jj, kk = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    vertices = np.stack([g[ii] - size / 2, g[jj] - size / 2, g[kk] - size], -1).reshape(-1, 3)

    def vid(i: np.ndarray, j: np.ndarray, k: np.ndarray) -> np.ndarray:
        return (i * n + j) * n + k

    ci, cj, ck = (a.ravel() for a in np.meshgrid(*(np.arange(cells),) * 3, indexing="ij"))
    tets = []
    for perm in permutations(range(3)):
        # Path from corner (0,0,0) to (1,1,1) of the cell, one axis at a time.
        steps = np.zeros((4, 3), int)
        for s, axis in enumerate(perm):
            steps[s + 1 :, axis] += 1
        tets.append(np.stack([vid(ci + s[0], cj + s[1], ck + s[2]) for s in steps], -1))
    tets = np.concatenate(tets)
    vol = tet_volumes(vertices, tets)
    flip = vol < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    vol = np.abs(vol)
    expected = (size / cells) ** 3 / 6
    if not np.allclose(vol, expected, rtol=1e-9):
        raise MeshError("degenerate tetrahedra in the tool mesh")
    return TetMesh(vertices, tets, boundary_triangles(vertices, tets))


def boundary_triangles(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Faces (k, 3) used by exactly one tet, ordered so their normals point outward."""
    # Faces opposite each vertex, oriented outward for a positive tet (a, b, c, d).
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    faces = faces[counts[inverse.ravel()] == 1]
    # Check orientation against the mesh centre (valid for the convex cube).
    centre = vertices.mean(0)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    outward = np.einsum("ij,ij->i", normal, (a + b + c) / 3 - centre) > 0
    if not outward.all():
        raise MeshError("tool surface triangles are not consistently outward")
    return faces


def write_vtk(mesh: TetMesh, path: str | Path) -> Path:
    """Write the mesh as a legacy ASCII .vtk unstructured grid (VTK_TETRA = 10)."""
    path = Path(path)
    lines = [
        "# vtk DataFile Version 3.0",
        "drc tool tetrahedral mesh",
        "ASCII",
        "DATASET UNSTRUCTURED_GRID",
        f"POINTS {len(mesh.vertices)} double",
        *(" ".join(f"{c:.17g}" for c in v) for v in mesh.vertices),
        f"CELLS {len(mesh.tets)} {5 * len(mesh.tets)}",
        *("4 " + " ".join(str(int(i)) for i in t) for t in mesh.tets),
        f"CELL_TYPES {len(mesh.tets)}",
        *("10" for _ in mesh.tets),
    ]
    path.write_text("\n".join(lines) + "\n")
    return path
