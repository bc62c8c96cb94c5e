import numpy as np
import pytest
from pydrake.math import RigidTransform

from dishwash.world import fr3
from dishwash.world.fr3 import FR3_JOINTS, joint_limits, make_control_plant

# FACTS.md, FR3 joint limits: lower, upper, velocity, effort.
FACTS_LIMITS = np.array([
    (-2.7437, 2.7437, 2.62, 87),
    (-1.7837, 1.7837, 2.62, 87),
    (-2.9007, 2.9007, 2.62, 87),
    (-3.0421, -0.1518, 2.62, 87),
    (-2.8065, 2.8065, 5.26, 12),
    (0.5445, 4.5169, 4.18, 12),
    (-3.0159, 3.0159, 5.26, 12),
])
FACTS_MASSES = [2.40, 2.93, 2.94, 2.24, 2.62, 2.33, 1.82, 0.63]


@pytest.fixture(scope="module")
def control():
    return make_control_plant()


def test_flange_at_zero(control):
    plant, _, _ = control
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.zeros(plant.num_positions()))
    X = plant.CalcRelativeTransform(context, plant.GetFrameByName("fr3_link0"),
                                    plant.GetFrameByName("fr3_flange"))
    np.testing.assert_allclose(X.translation(), [0.088, 0.0, 0.926], atol=1e-9)
    # At q = 0 the flange points straight down.
    np.testing.assert_allclose(X.rotation().matrix()[:, 2], [0, 0, -1], atol=1e-9)


def test_joint_limits_match_facts(control):
    plant, arm, _ = control
    limits = joint_limits(plant, arm)
    np.testing.assert_allclose(limits["lower"], FACTS_LIMITS[:, 0])
    np.testing.assert_allclose(limits["upper"], FACTS_LIMITS[:, 1])
    np.testing.assert_allclose(limits["velocity"], FACTS_LIMITS[:, 2])
    np.testing.assert_allclose(limits["effort"], FACTS_LIMITS[:, 3])


def test_names_and_masses(control):
    plant, arm, hand = control
    assert plant.GetModelInstanceName(arm) == "fr3"
    assert plant.GetModelInstanceName(hand) == "hand"
    for name in FR3_JOINTS:
        assert plant.GetJointByName(name, arm).num_positions() == 1
    masses = [plant.GetBodyByName(f"fr3_link{i}", arm).default_mass() for i in range(8)]
    np.testing.assert_allclose(masses, FACTS_MASSES)
    for frame in ("fr3_link0", "fr3_flange"):
        plant.GetFrameByName(frame, arm)
    for frame in ("tcp", "left_pad", "right_pad"):
        plant.GetFrameByName(frame, hand)
    assert plant.GetBodyByName("fr3_hand", hand).default_mass() == pytest.approx(0.73)


def test_long_fingers_bent_135_degrees(control):
    """The tcp sits beyond the fingers' 45-degree bend: off the wrist axis, so the wrist stays
    out of a stream that falls onto the grasped dish."""
    plant, _, hand = control
    context = plant.CreateDefaultContext()
    X_HT = plant.CalcRelativeTransform(context, plant.GetFrameByName("fr3_hand"),
                                       plant.GetFrameByName("tcp"))
    p = X_HT.translation()
    assert p[2] > 0.15  # long fingers (the standard tcp is 0.1034 m from the flange)
    assert p[0] > 0.03  # bent sideways
    approach = X_HT.rotation().matrix()[:, 2]
    angle = np.degrees(np.arccos(approach @ [0, 0, 1]))
    assert 180 - angle == pytest.approx(135.0, abs=1e-6)


def test_pads_meet_at_zero_opening(control):
    plant, _, hand = control
    context = plant.CreateDefaultContext()
    for joint in fr3.FINGER_JOINTS:
        plant.GetJointByName(joint, hand).set_translation(context, 0.02)
    left = plant.GetFrameByName("left_pad").CalcPoseInWorld(context).translation()
    right = plant.GetFrameByName("right_pad").CalcPoseInWorld(context).translation()
    tcp = plant.GetFrameByName("tcp").CalcPoseInWorld(context).translation()
    assert np.linalg.norm(left - right) == pytest.approx(0.04, abs=1e-9)
    np.testing.assert_allclose((left + right) / 2, tcp, atol=1e-9)


def test_no_part_of_a_dish_fits_between_the_pad_spheres():
    """Each pad's spheres stand in rows and columns so close that no channel between two
    neighbouring rows or columns (surface to surface) is as wide as the thinnest part of a
    dish, the fork's 3.5 mm tines. With a 3 x 2 grid of 2 mm spheres the channel across a
    pad was 12 mm wide: cup seed 3's 12 mm handle bar wedged in it, and the finger dragged
    the cup over as the hand let go and backed out (stop 28)."""
    import xml.etree.ElementTree as ET

    from dishwash.world.dishes import DISHES, fork_boxes

    thinnest = min(min(size[:2]) for spec in DISHES.values() if spec.kind == "fork"
                   for _, size in fork_boxes(spec))
    root = ET.parse(fr3.HAND_URDF).getroot()
    pads = 0
    for link in root.iter("link"):
        spheres = [(np.array(c.find("origin").get("xyz").split(), float),
                    float(c.find("geometry/sphere").get("radius")))
                   for c in link.iter("collision") if "pad_sphere" in c.get("name")]
        if not spheres:
            continue
        pads += 1
        centres = np.array([p for p, _ in spheres])
        radius = max(r for _, r in spheres)
        assert len(spheres) >= 6 and np.ptp(centres[:, 1]) < 1e-12  # all in the pad's plane
        # the grid's own axes, along and across the bent pad: the x-z plane's principal axes
        xz = centres[:, [0, 2]] - centres[:, [0, 2]].mean(axis=0)
        grid = xz @ np.linalg.svd(xz, full_matrices=False)[2].T
        for axis in range(2):
            lines = np.unique(grid[:, axis].round(6))
            assert len(lines) >= 2
            assert np.diff(lines).max() - 2 * radius < thinnest, (link.get("name"), axis)
    assert pads == 2


def _pad_spheres(link):
    """(centres in the pad's plane, finger x-z, one row each; radius) of a finger's pad."""
    spheres = [(np.array(c.find("origin").get("xyz").split(), float),
                float(c.find("geometry/sphere").get("radius")))
               for c in link.iter("collision") if "pad_sphere" in c.get("name")]
    return np.array([p[[0, 2]] for p, _ in spheres]), max(r for _, r in spheres)


def test_a_fork_handle_across_a_pad_any_way_touches_spheres_far_apart_along_it():
    """Point contact gives one point per sphere: the grasp's friction about the line between
    the pads comes from the spheres the dish touches, and their spread. A strip as thin as a
    fork's handle, laid across a pad at any angle and anywhere within 6 mm of its middle,
    covers the tops of at least 5 spheres spread over 15 mm along it. With a 4 x 3 grid of
    3 mm spheres, some such strip covered none, and the orange fork's 4 mm handle, held by one
    sphere on each pad, spun in the fingers (fork seed 3, stop 33)."""
    import xml.etree.ElementTree as ET

    from dishwash.world.dishes import DISHES, fork_boxes

    thinnest = min(fork_boxes(spec)[0][1][2] for spec in DISHES.values() if spec.kind == "fork")
    assert 0.003 < thinnest < 0.0035  # the purple fork's handle
    pads = [link for link in ET.parse(fr3.HAND_URDF).getroot().iter("link")
            if any("pad_sphere" in c.get("name") for c in link.iter("collision"))]
    assert len(pads) == 2
    for link in pads:
        centres, _ = _pad_spheres(link)
        centres = centres - centres.mean(axis=0)
        for angle in np.radians(np.arange(0.0, 180.0, 2.5)):
            along = np.array([np.cos(angle), np.sin(angle)])
            across = np.array([-along[1], along[0]])
            for offset in np.arange(-0.006, 0.00601, 0.0005):
                inside = np.abs(centres @ across - offset) <= thinnest / 2
                assert inside.sum() >= 5, (link.get("name"), np.degrees(angle), offset)
                assert np.ptp((centres @ along)[inside]) >= 0.015


def test_a_fork_pinched_across_its_handle_does_not_turn_in_the_fingers():
    """The orange fork pinched across its handle at 40 N, held level 5 cm from the handle's
    middle, 1.5 mm off its 4 mm, under a 0.1 N m twist about the line between the pads (5
    times gravity's), the hand's approach at several angles: each pad touches it at several
    spheres, and it turns less than 2 degrees in 1.5 s (0.5-0.8 degrees). With a 4 x 3 grid
    of 3 mm spheres, 2 on each pad, and at 20 degrees it turned 8.9 degrees."""
    from pydrake.common.value import AbstractValue
    from pydrake.math import RotationMatrix
    from pydrake.multibody.math import SpatialForce
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import (
        AddMultibodyPlant,
        ExternallyAppliedSpatialForce,
        MultibodyPlantConfig,
    )
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

    from dishwash.world.dishes import DISHES, dish_sdf

    for approach in (20.0, 45.0, 70.0):
        builder = DiagramBuilder()
        plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
            time_step=0.001, contact_model="point", discrete_contact_approximation="lagged"),
            builder)
        hand = Parser(plant).AddModels(str(fr3.HAND_URDF))[0]
        Parser(plant).AddModelsFromString(dish_sdf("fork", DISHES["orange_fork"]), "sdf")
        X_HandTcp = plant.GetFrameByName("tcp", hand).GetFixedPoseInBodyFrame()
        X_WTcp = RigidTransform(RotationMatrix.MakeYRotation(np.radians(approach))
                                @ RotationMatrix.MakeXRotation(np.pi), [0, 0, 0.5])
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("fr3_hand", hand),
                         X_WTcp @ X_HandTcp.inverse())
        left, right = (plant.GetJointByName(n, hand) for n in fr3.FINGER_JOINTS)
        plant.AddCouplerConstraint(left, right, gear_ratio=1.0)
        plant.Finalize()
        fork = plant.GetBodyByName("fork")
        builder.Connect(builder.AddSystem(ConstantVectorSource([-40.0, -40.0])).get_output_port(),
                        plant.get_actuation_input_port(hand))
        twist = ExternallyAppliedSpatialForce()
        twist.body_index = fork.index()
        twist.F_Bq_W = SpatialForce([0, 0.1, 0], [0, 0, 0])
        source = builder.AddSystem(ConstantValueSource(AbstractValue.Make([twist])))
        builder.Connect(source.get_output_port(), plant.get_applied_spatial_force_input_port())
        simulator = Simulator(builder.Build())
        context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
        for finger in (left, right):
            finger.set_translation(context, 0.0082)  # 16.4 mm open, the handle 16 mm wide
        X_WO = RigidTransform([0.05, 0, 0.4995])  # the tcp 1.5 mm off the handle's middle
        plant.SetFreeBodyPose(context, fork, X_WO)
        simulator.AdvanceTo(1.5)
        results = plant.get_contact_results_output_port().Eval(context)
        touching = [plant.get_body(results.point_pair_contact_info(i).bodyA_index()).name()
                    + plant.get_body(results.point_pair_contact_info(i).bodyB_index()).name()
                    for i in range(results.num_point_pair_contacts())]
        for finger in ("leftfinger", "rightfinger"):
            assert sum(finger in t for t in touching) >= 3, (approach, touching)
        R = plant.EvalBodyPoseInWorld(context, fork).rotation()
        assert np.degrees((X_WO.rotation().inverse() @ R).ToAngleAxis().angle()) < 2.0


def test_hand_mounted_rotated_on_flange(control):
    plant, _, _ = control
    context = plant.CreateDefaultContext()
    X = plant.CalcRelativeTransform(context, plant.GetFrameByName("fr3_flange"),
                                    plant.GetFrameByName("fr3_hand"))
    assert X.IsNearlyEqualTo(fr3.X_FLANGE_HAND, 1e-12)
    assert not X.IsNearlyEqualTo(RigidTransform(), 1e-3)


def test_committed_urdfs_are_generated():
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate", fr3.MODELS_DIR / "generate.py")
    generate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generate)
    assert fr3.FR3_URDF.read_text() == generate.fr3_urdf()
    assert fr3.HAND_URDF.read_text() == generate.hand_urdf()
