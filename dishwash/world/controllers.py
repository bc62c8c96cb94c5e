"""The FR3's own 1 kHz joint controller and the hand's finger controller.

Arm: Polymetis' joint PD with gravity compensation, tau = Kq (q_d - q) + Kqd (v_d - v) + g(q),
limited to the FR3's joint torques. The PD part runs on the plant's PD-controlled actuators
(evaluated implicitly by the discrete SAP solver at every 1 ms step, as the robot's real-time
loop would, and clamped to each actuator's effort limit); gravity compensation is Drake's
`InverseDynamics` on the robot's model of itself (arm + hand, not what it holds).

Hand: each finger is driven toward half the commanded opening by a PD force, saturated at the
commanded force limit (like the Franka Hand's grasp command); the station's plant couples the
two fingers, as the hand's one motor and rack do, so they move together.
"""

from __future__ import annotations

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex, PdControllerGains
from pydrake.systems.controllers import InverseDynamics
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import MatrixGain, Multiplexer

from dishwash.world.fr3 import FR3_JOINTS, KQ, KQD, make_control_plant

FINGER_KP = 20000.0  # N/m: a 2 mm squeeze already gives 40 N, so a grasp holds at the force limit
FINGER_KD = 30.0  # N s/m


def set_fr3_pd_gains(plant: MultibodyPlant, fr3: ModelInstanceIndex) -> None:
    """Gives the arm's actuators Polymetis' gains (before Finalize)."""
    for name, kp, kd in zip(FR3_JOINTS, KQ, KQD, strict=True):
        plant.GetJointActuatorByName(f"{name}_motor", fr3).set_controller_gains(
            PdControllerGains(p=kp, d=kd))


def add_fr3_controller(builder: DiagramBuilder, plant: MultibodyPlant, fr3: ModelInstanceIndex,
                       hand: ModelInstanceIndex):
    """Wires the arm controller. Returns the Multiplexer whose inputs 0 and 1 take q_d and v_d,
    and the controller's own plant (the caller must keep it alive as long as the diagram)."""
    control_plant, _, _ = make_control_plant()
    n_arm, n_hand = 7, plant.num_positions(hand)
    n = n_arm + n_hand
    # [q_arm, v_arm, q_hand, v_hand] -> [q_arm, q_hand, v_arm, v_hand]
    order = np.r_[0:7, 14:14 + n_hand, 7:14, 14 + n_hand:14 + 2 * n_hand]
    permute = np.eye(2 * n)[order]
    state = builder.AddNamedSystem("fr3_hand_state", Multiplexer([2 * n_arm, 2 * n_hand]))
    builder.Connect(plant.get_state_output_port(fr3), state.get_input_port(0))
    builder.Connect(plant.get_state_output_port(hand), state.get_input_port(1))
    reorder = builder.AddNamedSystem("fr3_state_reorder", MatrixGain(permute))
    builder.Connect(state.get_output_port(), reorder.get_input_port())
    gravity = builder.AddNamedSystem(
        "fr3_gravity_compensation",
        InverseDynamics(control_plant, InverseDynamics.InverseDynamicsMode.kGravityCompensation))
    builder.Connect(reorder.get_output_port(), gravity.get_input_port_estimated_state())
    select = builder.AddNamedSystem("fr3_gravity_arm", MatrixGain(np.eye(n)[:n_arm]))
    builder.Connect(gravity.get_output_port_generalized_force(), select.get_input_port())
    builder.Connect(select.get_output_port(), plant.get_actuation_input_port(fr3))
    desired = builder.AddNamedSystem("fr3_desired_state", Multiplexer([n_arm, n_arm]))
    builder.Connect(desired.get_output_port(), plant.get_desired_state_input_port(fr3))
    return desired, control_plant


def finger_forces(q: np.ndarray, v: np.ndarray, opening: float, force_limit: float) -> np.ndarray:
    """Force on each finger (positive opens) for a commanded opening and force limit."""
    target = np.clip(opening, 0.0, 0.08) / 2
    limit = abs(force_limit)
    return np.clip(FINGER_KP * (target - q) - FINGER_KD * v, -limit, limit)


class HandController(LeafSystem):
    """Finger position/force control of the Franka Hand.

    .. pydrake_system::

        name: HandController
        input_ports:
        - position
        - force_limit
        - state
        output_ports:
        - generalized_force
        - state_measured

    `state` is the hand's plant state [q_left, q_right, v_left, v_right]; `state_measured` is
    [opening, opening rate] with opening = q_left + q_right (m).
    """

    def __init__(self):
        super().__init__()
        self._position_port = self.DeclareVectorInputPort("position", 1)
        self._force_port = self.DeclareVectorInputPort("force_limit", 1)
        self._state_port = self.DeclareVectorInputPort("state", 4)
        self.DeclareVectorOutputPort("generalized_force", 2, self._calc_force)
        self.DeclareVectorOutputPort("state_measured", 2, self._calc_measured)

    def _calc_force(self, context, output: BasicVector) -> None:
        x = self._state_port.Eval(context)
        output.SetFromVector(finger_forces(x[:2], x[2:], self._position_port.Eval(context)[0],
                                           self._force_port.Eval(context)[0]))

    def _calc_measured(self, context, output: BasicVector) -> None:
        x = self._state_port.Eval(context)
        output.SetFromVector([x[0] + x[1], x[2] + x[3]])
