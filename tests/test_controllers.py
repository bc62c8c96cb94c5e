import numpy as np
from pydrake.systems.framework import DiagramBuilder

from dishwash.world.controllers import HandController, finger_forces


def test_finger_forces_close_open_and_saturate():
    q, v = np.array([0.02, 0.02]), np.zeros(2)
    assert np.all(finger_forces(q, v, 0.08, 40) > 0)  # opening
    assert np.all(finger_forces(q, v, 0.0, 40) < 0)  # closing
    np.testing.assert_allclose(finger_forces(q, v, 0.0, 40), [-40, -40])  # at the limit
    np.testing.assert_allclose(finger_forces(q, v, 0.04, 40), [0, 0])  # at the target
    np.testing.assert_allclose(finger_forces(q, v, 0.5, 70), [70, 70])  # opening clipped


def test_hand_controller_system():
    hand = HandController()
    context = hand.CreateDefaultContext()
    hand.GetInputPort("position").FixValue(context, [0.0])
    hand.GetInputPort("force_limit").FixValue(context, [25.0])
    hand.GetInputPort("state").FixValue(context, [0.01, 0.015, 0.0, -0.002])
    np.testing.assert_allclose(hand.GetOutputPort("generalized_force").Eval(context), [-25, -25])
    np.testing.assert_allclose(hand.GetOutputPort("state_measured").Eval(context),
                               [0.025, -0.002])
    builder = DiagramBuilder()
    builder.AddSystem(hand)  # a LeafSystem that Diagrams accept
