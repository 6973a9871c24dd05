"""Per-object surface meshes from one depth map (the supplementary's S_0^(o)).

Adjacent same-label pixels are triangulated; a triangle is kept only if its normal is within
`max_angle_deg` of the direction back to the camera: steeper triangles are either grazing
surfaces (unreliable depth) or bridges across a depth discontinuity inside one label.
Triangles are wound so that their front face looks at the camera that observed them (the
renderer culls back faces; see DESIGN.md section 5).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np


@dataclasses.dataclass
class SurfaceMesh:
    """A triangle mesh of one label; `pixels` is each vertex's flat source-pixel index."""

    label: int
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int32, front faces towards the observing camera
    pixels: np.ndarray  # (V,) int64 index into the (H*W) source image


@functools.lru_cache(maxsize=8)
def _grid_triangles(h: int, w: int) -> np.ndarray:
    idx = np.arange(h * w, dtype=np.int32).reshape(h, w)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    tris.flags.writeable = False
    return tris


def grid_triangles(shape: tuple[int, int]) -> np.ndarray:
    """(2*(H-1)*(W-1), 3) int32 flat pixel indices of the two triangles of every 2x2 pixel
    block: first all T1 = (a, c, b), then all T2 = (b, c, d), a, b the block's top pixels."""
    return _grid_triangles(int(shape[0]), int(shape[1]))


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(used vertices, faces re-indexed, indices of the used vertices) without sorting."""
    used = np.zeros(len(vertices), bool)
    used[faces] = True
    remap = np.cumsum(used, dtype=np.int64) - 1
    index = np.flatnonzero(used)
    return vertices[index], remap[faces].astype(np.int32), index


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
    v0 = pts[tris[:, 0]]
    e1, e2 = (pts[tris[:, 1]] - v0).T, (pts[tris[:, 2]] - v0).T
    normal = np.stack([e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]])
    to_cam = (camera_centre[:, None] - v0.T) - (e1 + e2) / 3.0  # camera minus centroid
    dot = (normal * to_cam).sum(0)
    norm = np.sqrt((normal * normal).sum(0) * (to_cam * to_cam).sum(0))
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(dot) / norm
    good = np.isfinite(cos) & (cos > np.cos(np.deg2rad(max_angle_deg)))
    flip = dot < 0
    tris = np.where(flip[:, None], tris[:, [0, 2, 1]], tris)[good]
    labels_of_tris = flat_seg[tris[:, 0]]
    out = {}
    for label in np.unique(labels_of_tris):
        verts, faces, index = compact(pts, tris[labels_of_tris == label])
        out[int(label)] = SurfaceMesh(int(label), verts, faces, index)
    return out
