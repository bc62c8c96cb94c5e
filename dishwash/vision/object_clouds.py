"""Per-object clouds: each camera's masked depth deprojected and fused, one cloud per prompt.

Objects whose prompts name the same colour (the paper's blue lever and a blue bowl) get the
same 2D mask; they are told apart in 3D: the shared cloud is cut into Euclidean clusters and
each object takes the cluster nearest where it was last seen.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from dishwash.recording.format import CameraInfo
from dishwash.vision.fusion import Cloud, Workspace, depth_image_to_metres, fuse

CLUSTER_GAP = 0.03  # m between points of different clusters


def clusters(cloud: Cloud, gap: float = CLUSTER_GAP, voxel: float = 0.01) -> list[Cloud]:
    """Clusters of a cloud whose points are more than `gap` apart (largest first): Open3D's
    DBSCAN with one point per core (single linkage cut at `gap`) on the cloud downsampled
    to `voxel`, each point then taking its nearest sample's cluster."""
    if len(cloud) == 0:
        return []
    coarse = cloud.to_open3d().voxel_down_sample(voxel) if len(cloud) > 200 else \
        cloud.to_open3d()
    samples = np.asarray(coarse.points)
    labels = np.asarray(coarse.cluster_dbscan(eps=gap, min_points=1)) if len(samples) > 1 \
        else np.zeros(1, int)
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(samples).query(cloud.points)
    full = labels[nearest]
    out = [Cloud(cloud.points[full == k], cloud.colors[full == k]) for k in np.unique(full)]
    return sorted(out, key=len, reverse=True)


def split_shared(cloud: Cloud, names: list[str], last: dict[str, np.ndarray],
                 min_points: int = 20) -> dict[str, Cloud]:
    """Gives each of `names` the cluster nearest its last position (a greedy match), those
    with no last position the largest left. Clusters under `min_points` (a segmenter's
    stray pixels) are no one's."""
    parts = [c for c in clusters(cloud) if len(c) >= min_points]
    out = {n: Cloud() for n in names}
    free = list(range(len(parts)))
    for name in sorted(names, key=lambda n: n not in last):  # the ones with a past first
        if not free:
            break
        if name in last:
            k = min(free, key=lambda j: np.linalg.norm(parts[j].points.mean(axis=0) - last[name]))
        else:
            k = free[0]  # the largest left
        out[name] = parts[k]
        free.remove(k)
    return out


def smooth_depth(depth_m: np.ndarray, mask: np.ndarray, window: int = 5,
                 outlier: float = 0.02, keep_thin: bool = False) -> np.ndarray:
    """The depth averaged over each pixel's `window` x `window` neighbours inside the same
    mask (normalized convolution: the background never bleeds into an object), twice: the
    second pass leaves out neighbours more than `outlier` metres from the first mean (mixed
    pixels at the silhouette). Depth-sensor noise is independent from pixel to pixel, so
    this divides it by up to `window`; 0 outside the mask or where too little is left, unless
    `keep_thin`: there the raw depth stays (a fingertip two pixels wide)."""
    valid = mask & (depth_m > 0)
    out = np.zeros_like(depth_m, dtype=np.float32)
    if not valid.any():
        return out
    d = np.where(valid, depth_m, 0).astype(np.float32)
    w = valid.astype(np.float32)
    k = (window, window)
    mean = cv2.boxFilter(d, -1, k, normalize=False) / np.maximum(
        cv2.boxFilter(w, -1, k, normalize=False), 1e-6)
    inlier = (valid & (np.abs(d - mean) < outlier)).astype(np.float32)
    total = cv2.boxFilter(inlier, -1, k, normalize=False)
    mean2 = cv2.boxFilter(d * inlier, -1, k, normalize=False) / np.maximum(total, 1e-6)
    keep = valid & (total >= 0.25 * window * window)
    out[keep] = mean2[keep]
    if keep_thin:
        thin = valid & ~keep
        out[thin] = d[thin]
    return out


def object_clouds(depths: dict[str, np.ndarray], cameras: list[CameraInfo],
                  masks: dict[str, dict[str, np.ndarray]], colors: dict[str, str],
                  last: dict[str, np.ndarray], workspace: Workspace, voxel: float = 0.004,
                  stride: int = 1, anchors: dict[str, str] | None = None,
                  smooth: dict[str, int] | None = None,
                  thin_objects: tuple[str, ...] = ()) -> dict[str, Cloud]:
    """{object: Cloud in W}; `colors` maps each object to its mask's key (its colour word),
    so objects sharing one are split in 3D. `anchors` maps an object to another whose
    position stands in for its own until it has been seen (the lever is on the faucet, by
    the outlet); objects with no anchor and no past take the largest clusters left. `smooth`
    maps objects to a window over which their masked depth is first averaged
    (`smooth_depth`); `thin_objects` keep their thin parts' raw depth."""
    anchors = anchors or {}
    by_key: dict[str, list[str]] = {}
    for obj, key in colors.items():
        by_key.setdefault(key, []).append(obj)
    out: dict[str, Cloud] = {}
    # Groups of one first: the anchors' clouds are then known to the shared groups.
    for objs in sorted(by_key.values(), key=len):
        if len(objs) > 1:
            last = dict(last)
            for o in objs:
                a = anchors.get(o)
                if o not in last and a in out and len(out[a]):
                    last[o] = out[a].points.mean(axis=0)
        window = max((smooth or {}).get(o, 0) for o in objs)
        thin = any(o in (thin_objects or ()) for o in objs)
        views = []
        for c in cameras:
            mask = masks[c.name][objs[0]]
            depth = smooth_depth(depths[c.name], mask, window, keep_thin=thin) \
                if window > 1 else depths[c.name]
            views.append((depth, c.K, c.X_WC, None, mask, stride))
        cloud = fuse(views, workspace, voxel)
        if len(objs) == 1:
            out[objs[0]] = largest_cluster(cloud)
        else:
            out.update(split_shared(cloud, objs, last))
    return out


def largest_cluster(cloud: Cloud) -> Cloud:
    """One object per prompt (the paper's assumption): its biggest cluster; a segmenter's
    false positives elsewhere in the scene fall away."""
    parts = clusters(cloud)
    return parts[0] if parts else cloud


class ObjectClouds(LeafSystem):
    """Per-object clouds from the depth images and the segmenter's masks.

    .. pydrake_system::

        name: ObjectClouds
        input_ports:
        - camera0.depth_image
        - ...
        - masks
        output_ports:
        - object_clouds

    Keeps each object's last centroid (abstract state, updated every `period`) to split
    objects that share a colour. `static` clouds (the environment) are passed through.
    """

    def __init__(self, cameras: list[CameraInfo], colors: dict[str, str], period: float,
                 workspace: Workspace | None = None, voxel: float = 0.004, stride: int = 1,
                 static: dict[str, Cloud] | None = None, anchors: dict[str, str] | None = None,
                 smooth: dict[str, int] | None = None, thin_objects: tuple[str, ...] = ()):
        super().__init__()
        self._anchors, self._smooth = dict(anchors or {}), dict(smooth or {})
        self._thin = tuple(thin_objects)
        self._static = dict(static or {})  # e.g. the environment, passed through
        self._cameras, self._colors = cameras, colors
        self._workspace, self._voxel, self._stride = workspace or Workspace(), voxel, stride
        self._depth = {c.name: self.DeclareAbstractInputPort(
            f"{c.name}.depth_image", AbstractValue.Make(ImageDepth32F())) for c in cameras}
        self._masks = self.DeclareAbstractInputPort("masks", AbstractValue.Make({}))
        self._last = self.DeclareAbstractState(AbstractValue.Make({}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort("object_clouds", lambda: AbstractValue.Make({}),
                                       self._calc)

    def _clouds(self, context) -> dict[str, Cloud]:
        depths = {c.name: depth_image_to_metres(self._depth[c.name].Eval(context))
                  for c in self._cameras}
        masks = self._masks.Eval(context)
        last = context.get_abstract_state(self._last).get_value()
        return object_clouds(depths, self._cameras, masks, self._colors, last,
                             self._workspace, self._voxel, self._stride, self._anchors,
                             self._smooth, self._thin)

    def _calc(self, context, output) -> None:
        output.set_value({**self._static, **self._clouds(context)})

    def _update(self, context, state) -> None:
        last = dict(context.get_abstract_state(self._last).get_value())
        for name, cloud in self.get_output_port().Eval(context).items():
            if name not in self._static and len(cloud) >= 20:
                last[name] = cloud.points.mean(axis=0)
        state.get_mutable_abstract_state(self._last).set_value(last)
