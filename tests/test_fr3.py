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
