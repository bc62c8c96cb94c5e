"""Object pose estimation (paper step e): ICP of each object's segmented cloud against its
model cloud. A global alignment (FPFH features + RANSAC, Open3D) starts the first frame and
restarts after tracking is lost; afterwards each frame starts from the last estimate. Every
estimate carries ICP's fitness (the fraction of observed points with a model point within the
threshold) and inlier RMSE.

Symmetric objects (a bowl is symmetric about its z axis) have no defined angle about their
axis: tracking keeps the one closest to the previous estimate, and scores (ADD-S) ignore it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from dishwash.vision.fusion import Cloud

REG = o3d.pipelines.registration


@dataclass(frozen=True)
class PoseEstimate:
    X_WO: RigidTransform
    fitness: float
    rmse: float
    tracked: bool  # started from the previous estimate (False: a global alignment)

    @property
    def ok(self) -> bool:
        return self.fitness >= MIN_FITNESS


MIN_FITNESS = 0.6
MIN_POINTS = 20  # fewer observed points than this, and a frame is not posed


def _one_thread(f):
    """Runs `f` with Open3D on one thread. Its ICP sums the correspondences in parallel, so
    on two threads the same call gives poses that differ in the last bits from run to run
    (measured: up to 3e-16 over 20 calls), and RANSAC with correspondence checkers is
    nondeterministic in parallel too; the planners downstream turn such differences into
    different plans. On one thread the same input gives the same pose."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        previous = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)
        try:
            return f(*args, **kwargs)
        finally:
            o3d.utility.set_max_threads(previous)

    return wrapper


def _with_normals(pcd: o3d.geometry.PointCloud, radius: float) -> o3d.geometry.PointCloud:
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return pcd


def _fpfh(pcd, voxel: float):
    return REG.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


@_one_thread
def global_alignment(model: Cloud, observed: Cloud, voxel: float = 0.005,
                     seed: int = 0) -> np.ndarray:
    """X_WO that roughly maps the model (in O) onto the observed points (in W): centroid
    alignment refined by FPFH + RANSAC feature matching."""
    o3d.utility.random.seed(seed)
    src = _with_normals(model.to_open3d().voxel_down_sample(voxel), 2 * voxel)
    dst = _with_normals(observed.to_open3d().voxel_down_sample(voxel), 2 * voxel)
    # Quiet: Open3D prints its warnings on stdout, where `--json` output goes.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        result = REG.registration_ransac_based_on_feature_matching(
            src, dst, _fpfh(src, voxel), _fpfh(dst, voxel), True, 1.5 * voxel,
            REG.TransformationEstimationPointToPoint(False), 3,
            [REG.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             REG.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            REG.RANSACConvergenceCriteria(50000, 0.999))
    return np.asarray(result.transformation)


_TARGETS: dict[tuple[int, float], tuple[np.ndarray, o3d.geometry.PointCloud]] = {}


def _target(model: Cloud, voxel: float) -> o3d.geometry.PointCloud:
    """The model downsampled with normals, computed once per model cloud and voxel size (a
    memo: models do not change while they are tracked)."""
    key = (id(model.points), voxel)
    hit = _TARGETS.get(key)
    if hit is None or hit[0] is not model.points:
        if len(_TARGETS) > 64:
            _TARGETS.clear()
        hit = (model.points, _with_normals(model.to_open3d().voxel_down_sample(voxel),
                                           3 * voxel))
        _TARGETS[key] = hit
    return hit[1]


@_one_thread
def refine(model: Cloud, observed: Cloud, X_init: np.ndarray, threshold: float = 0.01,
           voxel: float = 0.003) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of the observed points onto the model. Returns (X_WO, fitness,
    rmse), fitness being the fraction of observed points matched."""
    model_pcd = _target(model, voxel)
    obs = observed.to_open3d().voxel_down_sample(voxel)
    # Register the observation (source, in W) onto the model (target, in O): X_OW.
    result = REG.registration_icp(
        obs, model_pcd, threshold, np.linalg.inv(X_init),
        REG.TransformationEstimationPointToPlane(),
        REG.ICPConvergenceCriteria(max_iteration=60))
    X_WO = np.linalg.inv(np.asarray(result.transformation))
    return X_WO, float(result.fitness), float(result.inlier_rmse)


def _angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1)))


def estimate_pose(model: Cloud, observed: Cloud, previous: PoseEstimate | None = None,
                  voxel: float = 0.005, threshold: float = 0.01, seed: int = 0,
                  prior: RigidTransform | None = None) -> PoseEstimate:
    """One frame: track from `previous` when it was good; otherwise try a global alignment
    and the prior orientation (the last pose, or the model's own frame: models are built in
    world-aligned axes) placed on the observed centroid, and keep the best fit (thin, nearly
    symmetric objects such as a fork fit flipped almost as well: the prior breaks the tie).
    Raises ValueError if there is nothing to align."""
    if len(observed) < MIN_POINTS:
        raise ValueError(f"too few observed points ({len(observed)}) to estimate a pose")
    tracked = previous is not None and previous.ok
    if tracked:
        starts = [previous.X_WO.GetAsMatrix4()]
    else:
        R0 = (prior or (previous.X_WO if previous else RigidTransform())).rotation().matrix()
        centred = np.eye(4)
        centred[:3, :3] = R0
        centred[:3, 3] = observed.points.mean(axis=0) - R0 @ model.points.mean(axis=0)
        starts = [centred, global_alignment(model, observed, voxel, seed)]
    best = None
    for X0 in starts:
        if tracked:  # a small step from the last frame: one pass
            X, fitness, rmse = refine(model, observed, X0, 2 * threshold, voxel / 2)
        else:
            X, _, _ = refine(model, observed, X0, 3 * threshold, voxel)
            X, fitness, rmse = refine(model, observed, X, threshold, voxel / 2)
        score = fitness - 0.02 * _angle(X[:3, :3], starts[0][:3, :3])
        if best is None or score > best[0]:
            best = (score, X, fitness, rmse)
    _, X, fitness, rmse = best
    if tracked and fitness < MIN_FITNESS:  # lost: start again from scratch
        return estimate_pose(model, observed, None, voxel, threshold, seed, previous.X_WO)
    return PoseEstimate(RigidTransform(X), fitness, rmse, tracked)


def add_s(model_points: np.ndarray, X_est: RigidTransform, X_true: RigidTransform) -> float:
    """ADD-S: mean distance from each estimated model point to the closest true one (m)."""
    from scipy.spatial import cKDTree

    est = X_est.multiply(model_points.T).T
    true = X_true.multiply(model_points.T).T
    d, _ = cKDTree(true).query(est)
    return float(d.mean())


class IcpPoseEstimator(LeafSystem):
    """Poses of the objects from their segmented clouds, one ICP per object per update.

    .. pydrake_system::

        name: IcpPoseEstimator
        input_ports:
        - object_clouds
        - models
        output_ports:
        - poses

    `object_clouds` is {object: Cloud in W}; `poses` is {object: PoseEstimate} (X_WO in the
    world frame) for the clouds on the input now, each tracked from the estimate kept in
    abstract state, which the update every `period` seconds replaces with `poses` (so a
    system that reads `poses` in the same update sees this frame's estimates). The model
    clouds (in O) are given to the constructor, or else read from the `models` input port
    ({name: vision.models.Model}, e.g. a ModelBuilder's): nothing is estimated before they
    arrive; static models (the environment) and names in `skip` are not posed.
    """

    def __init__(self, models: dict[str, Cloud] | None, period: float, voxel: float = 0.005,
                 threshold: float = 0.01, skip: tuple[str, ...] = ()):
        super().__init__()
        self._models, self._voxel, self._threshold = models, voxel, threshold
        self._skip = skip
        self._clouds = self.DeclareAbstractInputPort("object_clouds", AbstractValue.Make({}))
        self._model_port = self.DeclareAbstractInputPort("models", AbstractValue.Make({}))
        self._state = self.DeclareAbstractState(AbstractValue.Make({}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort("poses", lambda: AbstractValue.Make({}), self._calc)

    def _model_clouds(self, context) -> dict[str, tuple[Cloud, RigidTransform | None]]:
        """{name: (model cloud, prior pose for the first estimate)}."""
        if self._models is not None:
            return {n: (m, None) for n, m in self._models.items()}
        return {n: (m.cloud, m.X_WO) for n, m in self._model_port.Eval(context).items()
                if not m.static and n not in self._skip}

    def _calc(self, context, output) -> None:
        old = context.get_abstract_state(self._state).get_value()
        models = self._model_clouds(context)
        if not models:
            output.set_value(dict(old))
            return
        clouds = self._clouds.Eval(context)
        new = dict(old)
        for name, (model, prior) in models.items():
            cloud = clouds.get(name)
            if cloud is None or len(cloud) < MIN_POINTS:
                continue  # unseen this frame: keep the last estimate
            previous = old.get(name)
            new[name] = estimate_pose(model, cloud, previous, self._voxel, self._threshold,
                                      prior=prior if previous is None else None)
        output.set_value(new)

    def _update(self, context, state) -> None:
        state.get_mutable_abstract_state(self._state).set_value(
            dict(self.get_output_port().Eval(context)))

    def estimates(self, context) -> dict[str, PoseEstimate]:
        """The estimates of the last update (from the state: nothing is recomputed)."""
        return context.get_abstract_state(self._state).get_value()
