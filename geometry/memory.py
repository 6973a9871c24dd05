"""mu: the persistent scene memory. Per object, fused surface meshes and an occupancy volume
in one world frame, moved by object motions and carved by every new depth map.

    memory = SceneMemory()                       # grid bounds from the first frame
    memory.integrate(depth, K, pose, seg, motions)   # motions: previous frame -> this one
    cond = memory.geometrize(target_pose, motions)   # Gamma({D_0..D_t}, K, P, {T})
    memory.surface_points(label)                     # (N, 3) fused surface, world
    memory.query(t)                                  # the scene as it was at frame t

Surfaces are the depth-map triangles of each frame (grazing ones dropped), stored as
fragments; where a new frame sees a stored surface again the `policy` decides: overwrite
(drop the old triangles there, default), refine (average old and new depth there, then
overwrite) or preserve (keep the old, add only what is new). Occupancy: see occupancy.py.
An object whose motion is unknown when a frame arrives is forgotten and rebuilt from that
frame on (its stored geometry is somewhere we do not know).
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np

from geometry import validation
from geometry.camera import backproject, project, transform_points, world_to_camera
from geometry.conditioning import BACKGROUND, Conditioning, ObjectGeometry, motion_of, render_sparse_depth, \
    reproject_flow
from geometry.geometrizer import GeometrizerConfig, object_extent
from geometry.occupancy import VoxelVolume
from geometry.render import NO_HIT, RenderItem, render_first_hit
from geometry.surface import surface_meshes

log = logging.getLogger(__name__)
POLICIES = ("overwrite", "refine", "preserve")


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    epsilon: float = 0.03  # carve to depth + epsilon (as Gamma)
    max_angle_deg: float = 80.0  # surface triangles steeper than this are dropped (as Gamma)
    resolution: int = 128  # voxels along the longest side of every object's grid
    # World-frame box of the background grid ((x0, y0, z0), (x1, y1, z1)); None: the first
    # frame's points and camera, padded by bounds_margin of the box size on every side.
    bounds: tuple | None = None
    bounds_margin: float = 0.1
    extent_scale: float = 1.5  # an object's hidden slab depth, as in GeometrizerConfig
    min_extent: float = 0.1
    truncation_voxels: float = 2.0  # signed-distance band of the occupancy fields
    policy: str = "overwrite"
    reobserved_tol: float = 0.02  # relative depth agreement for "this pixel sees a stored surface"

    def __post_init__(self):
        validation.check_positive("epsilon", self.epsilon)
        validation.check_positive("truncation_voxels", self.truncation_voxels)
        validation.check_positive("reobserved_tol", self.reobserved_tol)
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if not 4 <= int(self.resolution) <= 1024:
            raise ValueError(f"resolution must be in [4, 1024], got {self.resolution}")
        if self.bounds is not None:
            lo, hi = (np.asarray(b, np.float64) for b in self.bounds)
            if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
                raise ValueError(f"bounds must be ((x0, y0, z0), (x1, y1, z1)) with x1 > x0 etc., got {self.bounds}")

    def geometrizer(self) -> GeometrizerConfig:
        return GeometrizerConfig(epsilon=self.epsilon, max_angle_deg=self.max_angle_deg,
                                 extent_scale=self.extent_scale, min_extent=self.min_extent)


@dataclasses.dataclass
class _Fragment:
    vertices: np.ndarray  # (V, 3) world, current frame
    faces: np.ndarray  # (F, 3)
    frame: int


@dataclasses.dataclass
class _Object:
    label: int
    volume: VoxelVolume
    extent: float
    fragments: list = dataclasses.field(default_factory=list)

    def surface(self) -> tuple[np.ndarray, np.ndarray]:
        frags = [f for f in self.fragments if len(f.faces)]
        if not frags:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
        offsets = np.cumsum([0] + [len(f.vertices) for f in frags[:-1]])
        return (np.concatenate([f.vertices for f in frags]),
                np.concatenate([f.faces + o for f, o in zip(frags, offsets)]).astype(np.int32))

    def transport(self, transform: np.ndarray) -> None:
        self.volume.transport(transform)
        for f in self.fragments:
            f.vertices = transform_points(transform, f.vertices)


@dataclasses.dataclass
class MemorySnapshot:
    """The memory's scene at one frame (query(t)): per-object geometry and that frame's camera."""

    frame: int
    pose: np.ndarray
    K: np.ndarray
    objects: dict[int, ObjectGeometry]

    def surface_points(self, label: int | None = None) -> np.ndarray:
        return _points_of([o for l, o in self.objects.items() if label is None or l == label])


def _points_of(objects) -> np.ndarray:
    pts = []
    for o in objects:
        verts, faces = o.surface
        if len(faces):
            pts.append(verts[np.unique(faces)])
    return np.concatenate(pts) if pts else np.zeros((0, 3))


class SceneMemory:
    """Persistent scene memory mu (see the module docstring). `SceneMemory(resolution=64)`
    overrides single MemoryConfig fields."""

    def __init__(self, config: MemoryConfig | None = None, **overrides):
        cfg = config or MemoryConfig()
        self.config = dataclasses.replace(cfg, **overrides) if overrides else cfg
        self._objects: dict[int, _Object] = {}
        self._poses: list[np.ndarray] = []
        self._Ks: list[np.ndarray] = []
        self._to_current: list[dict[int, np.ndarray | None]] = []  # per frame: label -> frame t -> now
        self._last = None

    # ------------------------------------------------------------------ state
    @property
    def frames(self) -> int:
        return len(self._poses)

    @property
    def labels(self) -> list[int]:
        return sorted(self._objects)

    def _check_label(self, label):
        if label is not None and label not in self._objects:
            raise ValueError(f"label {label} is not in the memory (labels: {self.labels})")

    # -------------------------------------------------------------- integrate
    def integrate(self, depth, K, pose, seg=None, motions=None) -> None:
        """Transport stored geometry by `motions` (previous frame -> this one; None = static),
        carve every volume with this depth and fuse this frame's surfaces."""
        cfg = self.config
        depth, valid = validation.check_depth(depth)
        K = validation.check_intrinsics(K)
        pose = validation.check_se3("pose", pose)
        seg = validation.check_seg(seg, depth.shape)
        motions = validation.check_motions(motions)
        if self._last is not None and depth.shape != self._last["depth"].shape:
            raise ValueError(f"depth shape {depth.shape} differs from the memory's frames {self._last['depth'].shape}")
        frame = self.frames
        self._transport(motions)
        points = backproject(depth, K, pose)
        labels = [int(l) for l in np.unique(seg[valid])]
        if frame == 0 and not np.any(valid):
            log.warning("first frame has no valid depth: the memory stays empty until a frame has some")
        self._create_volumes(labels, points, valid, seg, pose)
        near = float(depth[valid].min()) if np.any(valid) else 0.0
        for label, obj in self._objects.items():
            mask = None
            if label != BACKGROUND and label in labels:
                extent = object_extent(points[valid & (seg == label)], cfg.geometrizer())
                if obj.volume.active_fraction == 1.0:  # created by this frame: claim its slab
                    mask = valid & (seg == label)
                obj.extent = max(obj.extent, extent)
            obj.volume.carve(depth, valid, K, pose, cfg.epsilon, cfg.truncation_voxels * obj.volume.voxel, near,
                             mask, obj.extent)
        self._fuse_surfaces(depth, valid, seg, K, pose, frame)
        self._poses.append(pose)
        self._Ks.append(K)
        self._to_current.append({label: np.eye(4) for label in self._objects})
        self._last = dict(depth=depth, valid=valid, seg=seg, K=K, pose=pose)

    def _transport(self, motions) -> None:
        for label in list(self._objects):
            transform = motion_of(label, motions)
            if transform is None:
                log.info("label %d: unknown motion, forgetting its stored geometry", label)
                del self._objects[label]
                for entry in self._to_current:
                    entry[label] = None
                continue
            if not np.allclose(transform, np.eye(4), atol=1e-12):
                self._objects[label].transport(transform)
            for entry in self._to_current:
                if entry.get(label) is not None:
                    entry[label] = transform @ entry[label]

    def _create_volumes(self, labels, points, valid, seg, pose) -> None:
        cfg = self.config
        res = int(cfg.resolution)
        if BACKGROUND not in self._objects and (np.any(valid) or cfg.bounds is not None):
            if cfg.bounds is not None:
                lo, hi = (np.asarray(b, np.float64) for b in cfg.bounds)
            else:
                pts = np.concatenate([points[valid], pose[None, :3, 3]])
                lo, hi = pts.min(0), pts.max(0)
                pad = cfg.bounds_margin * (hi - lo).max()
                lo, hi = lo - pad, hi + pad
            self._objects[BACKGROUND] = _Object(BACKGROUND, VoxelVolume(lo, hi, res, claim_all=True), cfg.min_extent)
        for label in labels:
            if label in self._objects:
                continue
            pts = points[valid & (seg == label)]
            extent = object_extent(pts, cfg.geometrizer())
            centre = 0.5 * (pts.min(0) + pts.max(0))
            half = 0.5 * float(np.ptp(pts, axis=0).max()) + extent + 2 * cfg.epsilon
            self._objects[label] = _Object(label, VoxelVolume(centre - half, centre + half, res, claim_all=False), extent)

    def _fuse_surfaces(self, depth, valid, seg, K, pose, frame) -> None:
        cfg = self.config
        shape = depth.shape
        if cfg.policy in ("refine", "preserve") and frame > 0:
            stored_label, stored_depth = self._render_surfaces(K, pose, shape)
            seen = valid & (stored_label == seg) & (np.abs(stored_depth - depth) <= cfg.reobserved_tol * depth + cfg.epsilon)
            if cfg.policy == "refine":
                depth = np.where(seen, 0.5 * (depth + stored_depth), depth).astype(np.float32)
        points = backproject(depth, K, pose)
        new = surface_meshes(points, valid, seg, pose[:3, 3], cfg.max_angle_deg)
        for label, mesh in new.items():
            obj = self._objects.get(label)
            if obj is None:
                continue
            faces = mesh.faces
            if cfg.policy == "preserve" and frame > 0:
                faces = faces[~seen.ravel()[mesh.pixels[faces]].all(1)]
            else:  # overwrite / refine: drop stored triangles this frame sees again
                covered = np.zeros(depth.size, bool)
                covered[mesh.pixels] = True
                for frag in obj.fragments:
                    frag.faces = frag.faces[~self._reobserved(frag, covered, depth, valid, seg == label, K, pose)]
            obj.fragments = [f for f in obj.fragments if len(f.faces)]
            if len(faces):
                obj.fragments.append(_Fragment(mesh.vertices, faces, frame))

    def _reobserved(self, frag, covered, depth, valid, same_label, K, pose) -> np.ndarray:
        """(F,) faces whose centroid projects onto a pixel that sees the same surface now."""
        if len(frag.faces) == 0:
            return np.zeros(0, bool)
        h, w = depth.shape
        centroid = frag.vertices[frag.faces].mean(1)
        uv, z = project(world_to_camera(centroid, pose), K)
        col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        flat = np.where(inside, row * w + col, 0).astype(np.int64)
        d = depth.ravel()[flat]
        ok = inside & covered[flat] & valid.ravel()[flat] & same_label.ravel()[flat]
        return ok & (np.abs(z - d) <= self.config.reobserved_tol * d + self.config.epsilon)

    def _render_surfaces(self, K, pose, shape):
        items, labels = [], []
        for i, (label, obj) in enumerate(sorted(self._objects.items())):
            verts, faces = obj.surface()
            items.append(RenderItem(verts, faces, i))
            labels.append(label)
        depth = np.zeros(shape, np.float32)
        label = np.full(shape, -1, np.int64)
        if not any(len(it.faces) for it in items):
            return label, depth
        code, depth = render_first_hit(items, K, pose, shape, znear=1e-3, zfar=1e3)
        label[code != NO_HIT] = np.asarray(labels)[code[code != NO_HIT]]
        return label, depth

    # ----------------------------------------------------------------- output
    def _geometry(self) -> list[ObjectGeometry]:
        return [ObjectGeometry(label, obj.surface(), obj.volume.undersurface())
                for label, obj in sorted(self._objects.items())]

    def geometrize(self, target_pose, motions=None, K=None, shape=None) -> Conditioning:
        """Gamma from the accumulated memory: sparse depth from every frame seen so far, flow
        from the last frame's depth. `motions`: last integrated frame -> target."""
        if self._last is None:
            raise ValueError("the memory is empty: integrate a frame first")
        target_pose = validation.check_se3("target_pose", target_pose)
        motions = validation.check_motions(motions)
        K = self._last["K"] if K is None else validation.check_intrinsics(K)
        shape = self._last["depth"].shape if shape is None else tuple(int(s) for s in shape)
        sparse, sparse_valid, kind, label = render_sparse_depth(self._geometry(), motions, K, target_pose, shape)
        last = self._last
        if shape == last["depth"].shape:
            flow, flow_valid = reproject_flow(last["depth"], last["valid"], last["seg"], last["K"], last["pose"],
                                              target_pose, motions)
        else:  # flow lives on the source grid; another size has none
            flow, flow_valid = np.zeros(shape + (2,), np.float32), np.zeros(shape, bool)
        return Conditioning(flow, flow_valid, sparse, sparse_valid, kind, label)

    def surface_points(self, label: int | None = None) -> np.ndarray:
        """(N, 3) fused surface points (world, current frame) of one object or all."""
        self._check_label(label)
        return _points_of([ObjectGeometry(l, o.surface(), (None, None)) for l, o in self._objects.items()
                           if label is None or l == label])

    def surface_mesh(self, label: int):
        """trimesh.Trimesh of an object's fused surface (world, current frame)."""
        import trimesh
        self._check_label(label)
        verts, faces = self._objects[label].surface()
        return trimesh.Trimesh(verts, faces, process=False)

    def undersurface_mesh(self, label: int):
        """trimesh.Trimesh of the boundary of an object's hidden space (faces look into free space)."""
        import trimesh
        self._check_label(label)
        verts, faces = self._objects[label].volume.undersurface()
        return trimesh.Trimesh(verts, faces, process=False)

    def hidden_volume(self, label: int) -> VoxelVolume:
        self._check_label(label)
        return self._objects[label].volume

    def query(self, t: int) -> MemorySnapshot:
        """mu_t(t'): the scene geometry at an earlier frame t, from everything fused so far."""
        if not isinstance(t, (int, np.integer)) or not 0 <= t < self.frames:
            raise ValueError(f"t must be a frame index in [0, {self.frames}), got {t!r}")
        objects = {}
        for geom in self._geometry():
            to_now = self._to_current[t].get(geom.label)
            if to_now is None:
                continue  # unknown motion since t: where it was then is not known
            back = np.linalg.inv(to_now)
            objects[geom.label] = ObjectGeometry(
                geom.label, (transform_points(back, geom.surface[0]), geom.surface[1]),
                (transform_points(back, geom.undersurface[0]), geom.undersurface[1]))
        return MemorySnapshot(int(t), self._poses[t], self._Ks[t], objects)
