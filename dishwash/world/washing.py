"""Dirt on the dishes and water in them.

Each dirt spot (ketchup or mustard) is a small disc on the dish's inner surface. A spot that
has been under the running stream for `WASH_TIME` seconds in total is washed off and its disc
disappears (it is geometry of this system's own SceneGraph source, parked out of sight once
washed). A bowl or cup whose opening is under the stream fills with water up to what its tilt
lets it hold; tipping it pours the water out. The water's weight pulls on the dish through
the plant's applied-force input, so a full bowl is heavier to hold (as in the paper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Cylinder, FramePoseVector, GeometryFrame, Rgba, SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import LeafSystem

from dishwash.world.dishes import DIRT_RGBA, DishSpec, bowl_capacity, dirt_points
from dishwash.world.faucet import PARKED, stream_axis_hits
from dishwash.world.kitchens import KitchenSpec
from dishwash.world.scene_geometry import register_visible

WASH_TIME = 1.0  # seconds under the stream to wash a spot off
SPLASH = 0.02  # the stream washes this far around its cylinder (m)
FLOW = 1.2e-4  # m^3/s, about 7 l/min
SPILL_TILT = math.radians(75.0)  # a dish tipped this far holds no water
WATER_DENSITY = 1000.0
UPDATE_PERIOD = 0.01


@dataclass
class DishWash:
    """The wash state of one dish."""

    exposure: np.ndarray  # seconds each dirt spot has spent under the stream
    water: float = 0.0  # m^3 of water in the dish

    @property
    def washed(self) -> np.ndarray:
        return self.exposure >= WASH_TIME


@dataclass
class WashState:
    dishes: dict[str, DishWash] = field(default_factory=dict)

    def copy(self) -> WashState:
        return WashState({k: DishWash(v.exposure.copy(), v.water) for k, v in self.dishes.items()})


@dataclass(frozen=True)
class _Dish:
    name: str
    spec: DishSpec
    body_index: int
    points_O: np.ndarray
    normals_O: np.ndarray
    capacity: float


def tilt(R_WO: RotationMatrix) -> float:
    """Angle between the dish's z axis and the world's up."""
    return math.acos(float(np.clip(R_WO.matrix()[2, 2], -1.0, 1.0)))


def step_dish(state: DishWash, dish: _Dish, X_WO: RigidTransform, water_on: bool,
              kitchen: KitchenSpec, dt: float) -> DishWash:
    """One update of a dish's dirt and water (the plain algorithm of `Washing`)."""
    exposure = state.exposure.copy()
    if water_on and len(exposure):
        p_W = X_WO.multiply(dish.points_O.T).T
        n_W = X_WO.rotation().multiply(dish.normals_O.T).T
        hit = stream_axis_hits(p_W, kitchen, SPLASH) & (n_W[:, 2] > 0.1)
        exposure[hit] += dt
    capacity = dish.capacity * max(0.0, 1.0 - tilt(X_WO.rotation()) / SPILL_TILT)
    water = state.water
    if water_on and dish.capacity > 0 and _opening_under_stream(dish, X_WO, kitchen):
        water += FLOW * dt
    return DishWash(exposure, min(water, capacity))


def _opening_under_stream(dish: _Dish, X_WO: RigidTransform, kitchen: KitchenSpec) -> bool:
    """Whether the stream's axis passes through the dish's rim circle from above."""
    n = X_WO.rotation().matrix()[:, 2]
    if n[2] < 0.2:
        return False
    c = X_WO.multiply(np.array([0, 0, dish.spec.height]))
    out = kitchen.outlet_position
    s = (out - c) @ n / n[2]  # the vertical line through the outlet meets the rim plane
    p = out - np.array([0, 0, s])
    return bool(np.linalg.norm(p - c) < dish.spec.radius - dish.spec.wall and p[2] < out[2])


class Washing(LeafSystem):
    """Dirt and water of every dish.

    .. pydrake_system::

        name: Washing
        input_ports:
        - body_poses
        - water_on
        output_ports:
        - wash_state
        - geometry_pose
        - spatial_forces
    """

    def __init__(self, plant: MultibodyPlant, scene_graph: SceneGraph, kitchen: KitchenSpec,
                 dishes: dict[str, DishSpec], seed: int):
        super().__init__()
        self._kitchen = kitchen
        self._dishes: list[_Dish] = []
        self._source_id = scene_graph.RegisterSource("dirt")
        self._frames: list[tuple[int, int, object]] = []  # (dish, spot, frame id)
        for d, (name, spec) in enumerate(dishes.items()):
            body = plant.GetBodyByName(name)
            points, normals = dirt_points(spec, seed + d)
            dish = _Dish(name, spec, int(body.index()), points, normals, bowl_capacity(spec))
            self._dishes.append(dish)
            for i in range(len(points)):
                frame = scene_graph.RegisterFrame(self._source_id,
                                                  GeometryFrame(f"{name}_dirt{i}"))
                self._register_spot(scene_graph, frame, spec, int(body.index()), f"{name}{i}")
                self._frames.append((d, i, frame))
        initial = WashState({d.name: DishWash(np.zeros(len(d.points_O))) for d in self._dishes})
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(initial))
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()]))
        self._water_port = self.DeclareVectorInputPort("water_on", 1)
        self.DeclarePeriodicUnrestrictedUpdateEvent(UPDATE_PERIOD, 0.0, self._update)
        self.DeclareStateOutputPort("wash_state", self._state_index)
        self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc_poses)
        self.DeclareAbstractOutputPort(
            "spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
            self._calc_forces)

    @property
    def source_id(self):
        return self._source_id

    @property
    def state_index(self):
        return self._state_index

    def dirt_points(self, dish: str) -> tuple[np.ndarray, np.ndarray]:
        """The dish's dirt spots and their surface normals in its own frame."""
        d = next(d for d in self._dishes if d.name == dish)
        return d.points_O, d.normals_O

    def step(self, old: WashState, poses, water: bool, dt: float) -> WashState:
        """The wash state after `dt` with the dishes at `poses` (indexed by body)."""
        return WashState({d.name: step_dish(old.dishes[d.name], d, poses[d.body_index], water,
                                            self._kitchen, dt) for d in self._dishes})

    def _register_spot(self, scene_graph, frame, spec: DishSpec, label: int, name: str) -> None:
        # Dirt is part of its dish in label images.
        register_visible(scene_graph, self._source_id, frame, Cylinder(0.011, 0.0015),
                         RigidTransform(), f"dirt_{name}", Rgba(*DIRT_RGBA[spec.dirt]), label)

    def _update(self, context, state) -> None:
        poses = self._poses_port.Eval(context)
        on = bool(self._water_port.Eval(context)[0] > 0.5)
        old = context.get_abstract_state(self._state_index).get_value()
        state.get_mutable_abstract_state(self._state_index).set_value(
            self.step(old, poses, on, UPDATE_PERIOD))

    def _calc_poses(self, context, output) -> None:
        poses = self._poses_port.Eval(context)
        wash = context.get_abstract_state(self._state_index).get_value()
        value = output.get_mutable_value()
        value.clear()
        for d, i, frame in self._frames:
            dish = self._dishes[d]
            if wash.dishes[dish.name].washed[i]:
                value.set_value(frame, PARKED)
                continue
            n = dish.normals_O[i]
            R_OS = RotationMatrix.MakeFromOneVector(n, 2)
            X_OS = RigidTransform(R_OS, dish.points_O[i])
            value.set_value(frame, poses[dish.body_index].multiply(X_OS))

    def _calc_forces(self, context, output) -> None:
        wash = context.get_abstract_state(self._state_index).get_value()
        forces = []
        for dish in self._dishes:
            water = wash.dishes[dish.name].water
            if water <= 0:
                continue
            f = ExternallyAppliedSpatialForce()
            f.body_index = BodyIndex(dish.body_index)
            f.p_BoBq_B = np.array([0, 0, dish.spec.height / 3])
            f.F_Bq_W = SpatialForce(np.zeros(3), np.array([0, 0, -WATER_DENSITY * water * 9.81]))
            forces.append(f)
        output.set_value(forces)
