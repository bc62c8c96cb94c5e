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
# ungrown, its rails met the lab's nowhere (the best match was elsewhere, 0.62, against 0.83
# grown by 2 cells at the home rack)
GROW = 2
RADIUS = 0.2  # m: the template's disc round the set-down (a rack is some 30 cm across)
BELOW, ABOVE = 0.08, 0.15  # m: the template's heights kept below and above the set-down
YAW_STEP = 10.0  # degrees between the template's turns
TIE = 0.02  # matches this close to the best count as the best: the smallest turn wins
ICP_THRESHOLDS = (0.02, 0.01)  # m: ICP's correspondence distance, coarse then fine
MIN_SCORE = 0.5  # the correlation below which the support is not there
MIN_FITNESS = 0.5  # the template's points with a scene point within FIT_DISTANCE, at least
FIT_DISTANCE = 0.01  # m


@dataclass(frozen=True)
class SupportEstimate:
    X_delta: RigidTransform  # maps the template (demonstration, W) onto this scene (W)
    score: float  # the height maps' correlation at the match
    fitness: float  # the template's points with a scene point within FIT_DISTANCE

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


def _fitness(template: np.ndarray, tree: cKDTree, X: RigidTransform) -> float:
    d, _ = tree.query(X.multiply(template.T).T, k=1, distance_upper_bound=FIT_DISTANCE)
    return float(np.mean(np.isfinite(d)))


def _best_match(template: np.ndarray, scene: np.ndarray, center: np.ndarray,
                cell: float) -> tuple[float, float, np.ndarray, float]:
    """(score, yaw, the template's centre's (x, y) in the scene, the rise from the
    template's heights to the scene's: their median difference) of the best height-map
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
        r[~np.isfinite(r)] = -1.0
        i, j = np.unravel_index(int(np.argmax(r)), r.shape)
        xy = lo_s + (np.array([i, j]) + n / 2) * cell
        dz = float(np.median(scene_map[i:i + n, j:j + n][seen] - t_map[seen]))
        found.append((float(r[i, j]), float((yaw + np.pi) % (2 * np.pi) - np.pi), xy, dz))
    if not found:
        return -1.0, 0.0, center[:2].copy(), 0.0
    best = max(f[0] for f in found)
    return min((f for f in found if f[0] >= best - TIE), key=lambda f: abs(f[1]))


@_one_thread
def find_support(template: np.ndarray, scene: np.ndarray, center, cell: float = CELL
                 ) -> SupportEstimate:
    """Where the `template` (points of the demonstration's environment round `center`, W)
    stands in the `scene` (points of this scene's environment, W): the upright transform
    that maps the one onto the other (see the module docstring), with its score and
    fitness (`SupportEstimate.ok`: found)."""
    center = np.asarray(center, float)
    template, scene = np.asarray(template, float), np.asarray(scene, float)
    if len(template) < 10 or len(scene) < 10:
        return SupportEstimate(RigidTransform(), -1.0, 0.0)
    score, yaw, xy, dz = _best_match(template, scene, center, cell)
    turned = _turned(template, center, yaw)
    near = scene[np.linalg.norm(scene[:, :2] - xy, axis=1)
                 <= np.linalg.norm(turned[:, :2] - center[:2], axis=1).max() + 0.05]
    tree = cKDTree(scene)
    X = RigidTransform([*(xy - center[:2]), dz]).multiply(
        RigidTransform(RotationMatrix.MakeZRotation(yaw), center - _turned(
            center[None], np.zeros(3), yaw)[0]))
    if len(near) >= 10:
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(template))
        dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near))
        for threshold in ICP_THRESHOLDS:
            result = REG.registration_icp(src, dst, threshold, X.GetAsMatrix4(),
                                          REG.TransformationEstimationPointToPoint(),
                                          REG.ICPConvergenceCriteria(max_iteration=50))
            X = _upright(np.asarray(result.transformation))
    return SupportEstimate(X, score, _fitness(template, tree, X))
