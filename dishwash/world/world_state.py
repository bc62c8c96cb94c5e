"""Ground truth of the simulated world, for task checks and scorers only (a sim-only port).

Nothing that must also run on hardware may read `world_state`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.framework import LeafSystem

from dishwash.world.washing import WashState


@dataclass
class WorldState:
    """One instant of ground truth."""

    time: float = 0.0
    q_fr3: np.ndarray = field(default_factory=lambda: np.zeros(7))
    v_fr3: np.ndarray = field(default_factory=lambda: np.zeros(7))
    hand_opening: float = 0.0
    lever_angle: float = 0.0
    water_on: bool = False
    X_WO: dict[str, RigidTransform] = field(default_factory=dict)  # dish poses
    speed: dict[str, float] = field(default_factory=dict)  # dish |v| (m/s)
    contacts: dict[str, set[str]] = field(default_factory=dict)  # body -> bodies it touches
    tcp: np.ndarray | None = None  # where the hand's pads close (its "tcp" frame), in W
    dirt_left: dict[str, int] = field(default_factory=dict)
    water: dict[str, float] = field(default_factory=dict)  # m^3 in each dish

    def touching(self, a: str, b: str) -> bool:
        return b in self.contacts.get(a, set())


def contact_sets(plant: MultibodyPlant, results: ContactResults) -> dict[str, set[str]]:
    """Body name -> names of the bodies it is in contact with (point contact, the only
    contact model the station uses)."""
    out: dict[str, set[str]] = {}
    for i in range(results.num_point_pair_contacts()):
        info = results.point_pair_contact_info(i)
        a = plant.get_body(info.bodyA_index()).name()
        b = plant.get_body(info.bodyB_index()).name()
        out.setdefault(a, set()).add(b)
        out.setdefault(b, set()).add(a)
    return out


class WorldStateReporter(LeafSystem):
    """Collects the ground truth into a `WorldState`.

    .. pydrake_system::

        name: WorldStateReporter
        input_ports:
        - plant_state
        - body_poses
        - body_spatial_velocities
        - contact_results
        - water_on
        - wash_state
        output_ports:
        - world_state
    """

    def __init__(self, plant: MultibodyPlant, fr3: ModelInstanceIndex, hand: ModelInstanceIndex,
                 dish_names: list[str]):
        super().__init__()
        self._plant = plant
        self._fr3, self._hand = fr3, hand
        self._dishes = {n: int(plant.GetBodyByName(n).index()) for n in dish_names}
        tcp = plant.GetFrameByName("tcp", hand)
        self._tcp_body, self._X_BT = int(tcp.body().index()), tcp.GetFixedPoseInBodyFrame()
        self._lever = plant.GetJointByName("lever_joint")
        self._state_port = self.DeclareVectorInputPort(
            "plant_state", plant.num_multibody_states())
        self._poses_port = self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()]))
        self._vel_port = self.DeclareAbstractInputPort(
            "body_spatial_velocities", plant.get_body_spatial_velocities_output_port().Allocate())
        self._contact_port = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults()))
        self._water_port = self.DeclareVectorInputPort("water_on", 1)
        self._wash_port = self.DeclareAbstractInputPort(
            "wash_state", AbstractValue.Make(WashState()))
        self.DeclareAbstractOutputPort(
            "world_state", lambda: AbstractValue.Make(WorldState()), self._calc)

    def _calc(self, context, output) -> None:
        plant = self._plant
        x = self._state_port.Eval(context)
        q, v = x[:plant.num_positions()], x[plant.num_positions():]
        poses = self._poses_port.Eval(context)
        velocities = self._vel_port.Eval(context)
        wash = self._wash_port.Eval(context)
        q_hand = plant.GetPositionsFromArray(self._hand, q)
        output.set_value(WorldState(
            time=context.get_time(),
            q_fr3=plant.GetPositionsFromArray(self._fr3, q),
            v_fr3=plant.GetVelocitiesFromArray(self._fr3, v),
            hand_opening=float(q_hand.sum()),
            lever_angle=float(q[self._lever.position_start()]),
            water_on=bool(self._water_port.Eval(context)[0] > 0.5),
            X_WO={n: poses[i] for n, i in self._dishes.items()},
            speed={n: float(np.linalg.norm(velocities[i].translational()))
                   for n, i in self._dishes.items()},
            contacts=contact_sets(plant, self._contact_port.Eval(context)),
            tcp=poses[self._tcp_body].multiply(self._X_BT).translation(),
            dirt_left={n: int((~w.washed).sum()) for n, w in wash.dishes.items()},
            water={n: w.water for n, w in wash.dishes.items()},
        ))
