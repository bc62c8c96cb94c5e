"""What a held object is set down on (the drying rack), found again in another kitchen.

The demonstration's environment model holds the place where the hand set the object down:
`support_template` cuts it out of that model's points (the policy's environment cloud; its
Poisson surface fattens the rack's 8 mm rails to 3 cm blobs), a disc round the object's
position at the set-down. `find_support` finds the same shape in another scene's
environment cloud. A kitchen stands upright, so the search is over (x, y, yaw) only: the
template's height map, turned in steps, against the scene's (OpenCV's normalised
cross-correlation, `cv2.matchTemplate`: the mean height is taken out, so a lower counter
matches as well), then ICP (Open3D) from the best match, kept upright. Only the shape
counts, not the colour: the home kitchen's rack is white where the lab's is dark grey.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from pydrake.math import RigidTransform, RotationMatrix
from scipy.spatial import cKDTree

from dishwash.vision.pose import REG, _one_thread

CELL = 0.01  # m: the height maps' cells
# cells: each height map's cell takes the highest of its neighbours this far round. The
# rack's rails are 8 mm thick; the home kitchen's rack is 2 cm narrower than the lab's, and
# ungrown, their rails met nowhere (in the tests' kitchens the best match was elsewhere,
# 0.62, against 0.83 grown by 2 cells at the home rack)
GROW = 2
RADIUS = 0.2  # m: the template's disc round the set-down (a rack is some 30 cm across)
BELOW, ABOVE = 0.08, 0.15  # m: the template's heights kept below and above the set-down
YAW_STEP = 10.0  # degrees between the template's turns
# Matches this close to the best count as the best, and the smallest turn of them wins: a
# rack looks much the same turned a quarter or half a turn. The lab policies' templates
# matched the lab's own rack at 0.787-0.801 unturned and 0.797-0.831 turned half a turn; on
# cup seed 2's survey, at 0.698-0.718 unturned and 0.736-0.761 turned a quarter turn (its
# rails fit as well either way, 35 % and 38 %), and at 0.05 the cup was to be set down
# turned 90 degrees, which no arm configuration reached (stop 48)
TIE = 0.1
RISE = 0.03  # m: what stands this far above the surface round it is matched by ICP (the rails)
UNDER = 0.06  # m round the set-down where the surface it rests on is measured
ICP_THRESHOLDS = (0.03, 0.015)  # m: ICP's correspondence distance, coarse then fine
# The correlation, and the fraction of the template's raised points with a raised scene point
# within FIT_DISTANCE after the match, below which the support is not there. Where it is:
# 0.76-0.80 and 25-52 % for the three lab policies in the lab and at home (stop 47; 0.83
# and more, 87 % and more, in the tests' kitchens); in the tests' kitchens without a rack,
# 0.43 and 0 %.
MIN_SCORE = 0.6
MIN_FITNESS = 0.1
FIT_DISTANCE = 0.01  # m


@dataclass(frozen=True)
class SupportEstimate:
    X_delta: RigidTransform  # maps the template (demonstration, W) onto this scene (W)
    score: float  # the height maps' correlation at the match
    fitness: float  # its raised points with a raised scene point within FIT_DISTANCE

    @property
    def ok(self) -> bool:
        return self.score >= MIN_SCORE and self.fitness >= MIN_FITNESS


def support_template(points: np.ndarray, center, radius: float = RADIUS,
                     below: float = BELOW, above: float = ABOVE) -> np.ndarray:
    """The environment's points (W) within `radius` (in x, y) of `center`, from `below`
    under it to `above` over it."""
    p, c = np.asarray(points, float).reshape(-1, 3), np.asarray(center, float)
    return p[(np.linalg.norm(p[:, :2] - c[:2], axis=1) <= radius)
             & (p[:, 2] >= c[2] - below) & (p[:, 2] <= c[2] + above)]


def height_map(points: np.ndarray, lo: np.ndarray, shape: tuple[int, int],
               cell: float = CELL, grow: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(the highest z in each cell, which cells hold a point) of the points over the grid
    whose first cell's corner is `lo` (x, y); rows go along x, columns along y. An empty
    cell holds the median height; with `grow`, each cell then the highest within `grow`
    cells of it."""
    ij = np.floor((points[:, :2] - lo) / cell).astype(int)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
    ij, z = ij[inside], points[inside, 2]
    top = np.full(shape, -np.inf)
    np.maximum.at(top, (ij[:, 0], ij[:, 1]), z)
    seen = np.isfinite(top)
    top[~seen] = np.median(z) if len(z) else 0.0
    top = top.astype(np.float32)
    if grow:
        top = cv2.dilate(top, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    return top, seen


def _turned(points: np.ndarray, center: np.ndarray, yaw: float) -> np.ndarray:
    R = RotationMatrix.MakeZRotation(yaw).matrix()
    return (points - center) @ R.T + center


def _upright(X: np.ndarray) -> RigidTransform:
    """The transform with its rotation reduced to its turn about z."""
    yaw = float(np.arctan2(X[1, 0], X[0, 0]))
    return RigidTransform(RotationMatrix.MakeZRotation(yaw), X[:3, 3])


def _level(points: np.ndarray, bin_size: float = 0.005) -> float:
    """The height most of the points lie at (a histogram's peak, refined by the median of
    the points in its bin)."""
    z = points[:, 2]
    counts, edges = np.histogram(z, np.arange(z.min(), z.max() + 2 * bin_size, bin_size))
    k = int(np.argmax(counts))
    return float(np.median(z[(z >= edges[k]) & (z <= edges[k + 1])]))


def _raised(points: np.ndarray) -> np.ndarray:
    """The points RISE over their level (`_level`), flattened onto z = 0."""
    up = points[points[:, 2] > _level(points) + RISE] if len(points) else points
    return np.column_stack([up[:, :2], np.zeros(len(up))])


def _fitness(raised_t: np.ndarray, tree: cKDTree, X: RigidTransform) -> float:
    if not len(raised_t):
        return 0.0
    d, _ = tree.query(X.multiply(raised_t.T).T, k=1, distance_upper_bound=FIT_DISTANCE)
    return float(np.mean(np.isfinite(d)))


def _best_match(template: np.ndarray, scene: np.ndarray, center: np.ndarray,
                cell: float) -> tuple[float, float, np.ndarray]:
    """(score, yaw, the template's centre's (x, y) in the scene) of the best height-map
    match; of the matches within TIE of the best, the one turned least."""
    radius = float(np.linalg.norm(template[:, :2] - center[:2], axis=1).max())
    n = int(np.ceil(2 * radius / cell)) + 1
    lo_t = center[:2] - n * cell / 2
    lo_s = scene[:, :2].min(axis=0) - n * cell / 2
    shape = tuple(np.ceil((scene[:, :2].max(axis=0) + n * cell / 2 - lo_s) / cell).astype(int))
    scene_map, _ = height_map(scene, lo_s, shape, cell, GROW)
    found = []
    for yaw in np.deg2rad(np.arange(0.0, 360.0, YAW_STEP)):
        t_map, seen = height_map(_turned(template, center, yaw), lo_t, (n, n), cell, GROW)
        if seen.sum() < 10 or float(t_map[seen].std()) < 1e-4:
            continue
        r = cv2.matchTemplate(scene_map, t_map, cv2.TM_CCOEFF_NORMED,
                              mask=seen.astype(np.float32))
        # a window of the scene that is flat (the filled cells beyond what was seen) has no
        # variance: OpenCV gives NaN, inf or nonsense there
        r[~np.isfinite(r) | (r > 1.0 + 1e-4)] = -1.0
        i, j = np.unravel_index(int(np.argmax(r)), r.shape)
        xy = lo_s + (np.array([i, j]) + n / 2) * cell
        found.append((float(r[i, j]), float((yaw + np.pi) % (2 * np.pi) - np.pi), xy))
    if not found:
        return -1.0, 0.0, center[:2].copy()
    best = max(f[0] for f in found)
    return min((f for f in found if f[0] >= best - TIE), key=lambda f: abs(f[1]))


@_one_thread
def find_support(template: np.ndarray, scene: np.ndarray, center, cell: float = CELL
                 ) -> SupportEstimate:
    """Where the `template` (points of the demonstration's environment round `center`, W)
    stands in the `scene` (points of this scene's environment, W): the upright transform
    that maps the one onto the other, with its score and fitness (`SupportEstimate.ok`:
    found). The turn and the shift along the counter are the height maps' best match
    (`_best_match`), refined by ICP of what rises above the counter (`_raised`: the rails),
    kept if it fits them better; the rise is that of the surface the object rests on (the
    heights most points within UNDER of the set-down lie at, in each)."""
    center = np.asarray(center, float)
    template, scene = np.asarray(template, float), np.asarray(scene, float)
    if len(template) < 10 or len(scene) < 10:
        return SupportEstimate(RigidTransform(), -1.0, 0.0)
    score, yaw, xy = _best_match(template, scene, center, cell)
    radius = float(np.linalg.norm(template[:, :2] - center[:2], axis=1).max())
    near = scene[(np.linalg.norm(scene[:, :2] - xy, axis=1) <= radius + 0.05)
                 & (np.abs(scene[:, 2] - center[2]) <= max(BELOW, ABOVE) + 0.1)]
    X = RigidTransform([*(xy - center[:2]), 0.0]).multiply(
        RigidTransform(RotationMatrix.MakeZRotation(yaw), center - _turned(
            center[None], np.zeros(3), yaw)[0]))
    raised_t, raised_s = _raised(template), _raised(near)
    if len(raised_t) < 10 or len(raised_s) < 10:
        return SupportEstimate(X, score, 0.0)
    tree = cKDTree(raised_s)
    fitness = _fitness(raised_t, tree, X)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raised_t))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raised_s))
    X_icp = X
    for threshold in ICP_THRESHOLDS:
        result = REG.registration_icp(src, dst, threshold, X_icp.GetAsMatrix4(),
                                      REG.TransformationEstimationPointToPoint(),
                                      REG.ICPConvergenceCriteria(max_iteration=50))
        X_icp = _upright(np.asarray(result.transformation))
    X_icp = RigidTransform(X_icp.rotation(), [*X_icp.translation()[:2], 0.0])
    fitness_icp = _fitness(raised_t, tree, X_icp)
    if fitness_icp > fitness:
        X, fitness = X_icp, fitness_icp
    c_here = X.multiply(center)
    under_t = template[np.linalg.norm(template[:, :2] - center[:2], axis=1) <= UNDER]
    under_s = near[np.linalg.norm(near[:, :2] - c_here[:2], axis=1) <= UNDER]
    dz = _level(under_s) - _level(under_t) if len(under_t) and len(under_s) else 0.0
    return SupportEstimate(RigidTransform(X.rotation(), [*X.translation()[:2], dz]), score,
                           fitness)
