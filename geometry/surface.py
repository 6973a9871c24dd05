"""Per-object surface meshes from one depth map (the supplementary's S_0^(o)).

Adjacent same-label pixels are triangulated; a triangle is kept only if its normal is within
`max_angle_deg` of the direction back to the camera: steeper triangles are either grazing
surfaces (unreliable depth) or bridges across a depth discontinuity inside one label.
Triangles are wound so that their front face looks at the camera that observed them (the
renderer culls back faces; see DESIGN.md section 5).
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class SurfaceMesh:
    """A triangle mesh of one label; `pixels` is each vertex's flat source-pixel index."""

    label: int
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int32, front faces towards the observing camera
    pixels: np.ndarray  # (V,) int64 index into the (H*W) source image


def grid_triangles(shape: tuple[int, int]) -> np.ndarray:
    """(2*(H-1)*(W-1), 3) flat pixel indices of the two triangles of every 2x2 pixel block."""
    h, w = shape
    idx = np.arange(h * w).reshape(h, w)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])


def surface_meshes(points: np.ndarray, valid: np.ndarray, seg: np.ndarray, camera_centre: np.ndarray,
                   max_angle_deg: float = 80.0) -> dict[int, SurfaceMesh]:
    """{label: SurfaceMesh} from (H, W, 3) world points, (H, W) validity and (H, W) labels."""
    shape = valid.shape
    tris = grid_triangles(shape)
    flat_valid, flat_seg = valid.ravel(), seg.ravel()
    keep = flat_valid[tris].all(1)
    lab = flat_seg[tris]
    keep &= (lab[:, 0] == lab[:, 1]) & (lab[:, 0] == lab[:, 2])
    tris = tris[keep]
    pts = points.reshape(-1, 3)
    v0, v1, v2 = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    normal = np.cross(v1 - v0, v2 - v0)
    to_cam = camera_centre - (v0 + v1 + v2) / 3.0
    dot = np.einsum("ij,ij->i", normal, to_cam)
    norm = np.linalg.norm(normal, axis=1) * np.linalg.norm(to_cam, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(dot) / norm
    good = np.isfinite(cos) & (cos > np.cos(np.deg2rad(max_angle_deg)))
    flip = dot < 0
    tris = np.where(flip[:, None], tris[:, [0, 2, 1]], tris)[good]
    labels_of_tris = flat_seg[tris[:, 0]]
    out = {}
    for label in np.unique(labels_of_tris):
        faces = tris[labels_of_tris == label]
        used, inverse = np.unique(faces, return_inverse=True)
        out[int(label)] = SurfaceMesh(int(label), pts[used], inverse.reshape(-1, 3).astype(np.int32), used)
    return out
