import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from dishwash.world.station import DEPTH_UNIT, SimStation, hold_still, make_sim_station

from conftest import small

INPUTS = {"fr3.position": 7, "fr3.velocity": 7, "hand.position": 1, "hand.force_limit": 1}
VECTOR_OUTPUTS = {"fr3.position_measured": 7, "fr3.velocity_estimated": 7,
                  "fr3.torque_commanded": 7, "hand.state_measured": 2}


@pytest.fixture(scope="module", params=["lab", "home"])
def station_8(request):
    """Each kitchen with all eight cameras, small images."""
    return make_sim_station(scenario=small(request.param, cameras=8, width=160, height=120))


def test_ports(station_8):
    s = station_8
    assert isinstance(s, SimStation)
    assert s.HasSubsystemNamed("plant")
    for name, size in INPUTS.items():
        assert s.GetInputPort(name).size() == size
    for name, size in VECTOR_OUTPUTS.items():
        assert s.GetOutputPort(name).size() == size
    assert s.num_input_ports() == len(INPUTS)
    cams = [f"camera{i}" for i in range(8)]
    assert s.camera_names == cams
    expected = set(VECTOR_OUTPUTS) | {"world_state", "query_object"} | {
        f"{c}.{kind}" for c in cams for kind in ("rgb_image", "depth_image", "label_image")}
    assert {s.get_output_port(i).get_name() for i in range(s.num_output_ports())} == expected


def test_calibration(station_8):
    cal = station_8.camera_calibration()
    assert [c.name for c in cal] == station_8.camera_names
    for c in cal:
        assert (c.width, c.height) == (160, 120)
        # D435 intrinsics scaled to the width: fx = fy = 615 px at 640 x 480
        assert c.K[0, 0] == pytest.approx(615 * 160 / 640) and c.K[0, 0] == c.K[1, 1]
        assert c.K[0, 2] == pytest.approx(79.5) and c.K[1, 2] == pytest.approx(59.5)
        R = c.X_WC[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert c.depth_unit == DEPTH_UNIT


def _deproject(c, u, v, depth_m):
    p_C = np.linalg.solve(c.K, [u * depth_m, v * depth_m, depth_m])
    return c.X_WC[:3, :3] @ p_C + c.X_WC[:3, 3]


def test_every_camera_sees_the_sink(station_8):
    """Sink pixels in each label image have depths that, deprojected with K and X_WC, land
    in the sink's basin: the images and the calibration agree."""
    s = station_8
    context = s.CreateDefaultContext()
    labels = {name: label for label, name in s.labels().items()}
    k = s.kitchen
    (sx, sy), (lx, ly) = k.sink_center, k.sink_size
    for c in s.camera_calibration():
        label = s.GetOutputPort(f"{c.name}.label_image").Eval(context).data[:, :, 0]
        depth = s.GetOutputPort(f"{c.name}.depth_image").Eval(context).data[:, :, 0]
        assert depth.dtype == np.uint16
        vs, us = np.nonzero((label == labels["sink"]) & (depth > 0))
        assert len(us) > 0.02 * c.width * c.height, c.name
        pick = np.linspace(0, len(us) - 1, 25).astype(int)
        for u, v in zip(us[pick], vs[pick], strict=True):
            p = _deproject(c, u, v, depth[v, u] * c.depth_unit)
            assert abs(p[0] - sx) < lx / 2 + 0.03 and abs(p[1] - sy) < ly / 2 + 0.03, c.name
            assert k.sink_bottom_z - 0.03 < p[2] < k.counter_height + 0.03, c.name


def test_label_images_hold_every_dish_and_the_lever(station_8):
    s = station_8
    context = s.CreateDefaultContext()
    labels = {name: label for label, name in s.labels().items()}
    wanted = [*s.dishes, "lever", "outlet", "rack", "faucet"]
    seen_by = dict.fromkeys(wanted, 0)
    all_in_one = 0
    for name in s.camera_names:
        image = s.GetOutputPort(f"{name}.label_image").Eval(context).data
        for thing in wanted:
            seen_by[thing] += bool((image == labels[thing]).any())
        all_in_one += all((image == labels[t]).any() for t in [*s.dishes, "lever"])
    assert all_in_one >= 2  # label images that hold every dish and the lever at once
    assert all(n >= 3 for n in seen_by.values()), seen_by


def test_rgb_images_show_the_blue_lever_and_green_outlet(station_8):
    s = station_8
    context = s.CreateDefaultContext()
    labels = {name: label for label, name in s.labels().items()}
    image = s.GetOutputPort("camera0.rgb_image").Eval(context).data[:, :, :3].astype(int)
    label = s.GetOutputPort("camera0.label_image").Eval(context).data[:, :, 0]
    lever = image[label == labels["lever"]]  # the blue handle and its chrome hub
    assert np.mean(lever[:, 2] - lever[:, 0] > 60) > 0.3
    outlet = image[label == labels["outlet"]]
    assert np.median(outlet[:, 1] - outlet[:, 0]) > 60  # green


def test_pd_holds_a_pose_under_gravity():
    """Arm stretched out (a large gravity load): the PD + gravity compensation controller
    holds it within 0.01 rad for 2 s."""
    station = make_sim_station(scenario=small(cameras=1, width=64, height=48))
    context = station.CreateDefaultContext()
    q = np.array([0.4, 0.2, 0.0, -1.3, 0.0, 2.0, 0.5])  # hand 0.6 m out, clear of all
    station.plant().SetPositions(station.plant().GetMyContextFromRoot(context),
                                 station.plant().GetModelInstanceByName("fr3"), q)
    hold_still(station, context, q)
    simulator = Simulator(station, context)
    simulator.AdvanceTo(0.001)
    tau = station.GetOutputPort("fr3.torque_commanded").Eval(context)
    assert abs(tau[1]) > 5.0  # gravity on the shoulder
    worst = 0.0
    for t in np.arange(0.1, 2.0001, 0.1):
        simulator.AdvanceTo(t)
        q_now = station.GetOutputPort("fr3.position_measured").Eval(context)
        worst = max(worst, np.abs(q_now - q).max())
    assert worst < 0.01
    tau = station.GetOutputPort("fr3.torque_commanded").Eval(context)
    effort = np.array([87, 87, 87, 87, 12, 12, 12])
    assert np.all(np.abs(tau) <= effort + 1e-9)


def test_torque_is_limited_to_the_fr3_efforts():
    station = make_sim_station(scenario=small(cameras=1, width=64, height=48))
    context = station.CreateDefaultContext()
    hold_still(station, context, np.asarray(station.scenario.q0) + 2.0)  # a huge error
    Simulator(station, context).AdvanceTo(0.001)
    tau = station.GetOutputPort("fr3.torque_commanded").Eval(context)
    effort = np.array([87, 87, 87, 87, 12, 12, 12])
    assert np.all(np.abs(tau) <= effort + 1e-9)
    # Kq * 2 rad exceeds the effort limit on joints 3, 5, 6 and 7: those saturate.
    np.testing.assert_allclose(np.abs(tau[[2, 4, 5, 6]]), effort[[2, 4, 5, 6]])


def test_same_seed_same_world():
    a = make_sim_station(scenario=small(cameras=1, width=64, height=48, extra=", random_seed: 5"))
    b = make_sim_station(scenario=small(cameras=1, width=64, height=48, extra=", random_seed: 5"))
    results = []
    for s in (a, b):
        context = s.CreateDefaultContext()
        hold_still(s, context)
        Simulator(s, context).AdvanceTo(0.2)
        results.append(s.GetOutputPort("world_state").Eval(context))
    np.testing.assert_array_equal(results[0].q_fr3, results[1].q_fr3)
    assert results[0].X_WO["bowl"].IsExactlyEqualTo(results[1].X_WO["bowl"])
