import json

import cv2
import numpy as np
import pytest

from dishwash.recording.reader import open_recording
from dishwash.vision.segmentation import (
    ORACLE_ERRORS,
    ColorSegmenter,
    GroundedSamSegmenter,
    LabelOracle,
    SegmenterError,
    SegmenterSystem,
    color_word,
    degrade,
    make_segmenter,
)


def _patch_image():
    img = np.full((60, 80, 3), 200, np.uint8)
    img[10:30, 10:30] = (13, 64, 242)  # blue tape
    img[40:55, 50:70] = (13, 204, 38)  # green tape
    img[5:8, 70:73] = (13, 204, 38)  # a 9-pixel fleck of green
    return img


def test_color_words():
    assert color_word("the blue faucet lever") == "blue"
    assert color_word("a Pink bowl") == "pink"
    assert color_word("a human hand") == "skin"
    assert color_word("a bowl") is None


def test_color_segmenter_finds_the_tapes():
    seg = ColorSegmenter(min_area_fraction=0.01)
    img = _patch_image()
    blue = seg.segment(img, "the blue faucet lever")
    green = seg.segment(img, "the green water outlet")
    assert blue[10:30, 10:30].all() and blue.sum() == 400
    assert green[40:55, 50:70].all() and not green[5:8, 70:73].any()  # fleck removed
    assert not seg.segment(img, "a red bowl").any()
    with pytest.raises(SegmenterError, match="names no colour"):
        seg.segment(img, "a bowl")


def test_degrade():
    mask = np.zeros((100, 100), bool)
    mask[30:70, 30:70] = True
    rng = np.random.default_rng(0)
    out = degrade(mask, rng, ORACLE_ERRORS["realistic"])
    iou = (out & mask).sum() / (out | mask).sum()
    assert 0.75 < iou < 0.99  # ragged, but the object
    np.testing.assert_array_equal(degrade(mask, rng, ORACLE_ERRORS["clean"]), mask)
    lost = sum(not degrade(mask, np.random.default_rng(i), ORACLE_ERRORS["realistic"]).any()
               for i in range(500))
    assert 2 <= lost <= 25  # the odd lost frame


def _truth(root, camera, frame, name):
    names = json.loads((root / "ground_truth" / "labels.json").read_text())
    ids = [int(k) for k, v in names.items() if v == name]
    label = cv2.imread(str(root / "ground_truth" / "labels" / camera / f"{frame:06d}.png"),
                       cv2.IMREAD_UNCHANGED)
    return np.isin(label, ids)


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_on_a_demo(bowl_demo):
    rec = open_recording(bowl_demo)
    frame = rec.meta.empty_frames[1] + 2
    prompts = rec.meta.prompts
    color = make_segmenter("color")
    oracle = make_segmenter("label", recording_root=bowl_demo, noise="realistic", seed=1)
    assert oracle.is_oracle and not color.is_oracle
    ious = {"bowl": []}
    for cam in rec.camera_names:
        rgb = rec.read_rgb(cam, frame)
        bowl = _truth(bowl_demo, cam, frame, "bowl")
        if bowl.sum() > 20:
            ious["bowl"].append(_iou(oracle.segment(rgb, prompts["bowl"], camera=cam,
                                                    frame=frame), bowl))
            # the colour segmenter sees the blue bowl (and the blue lever: 3D sorts them)
            if bowl.sum() > 100:
                blue = color.segment(rgb, prompts["bowl"])
                assert (blue & bowl).sum() > 0.6 * bowl.sum()
    assert ious["bowl"] and np.median(ious["bowl"]) > 0.6
    with pytest.raises(SegmenterError, match="not one of this recording's prompts"):
        oracle.segment(rec.read_rgb("camera0", 0), "a teapot", camera="camera0", frame=0)


@pytest.mark.parametrize("kitchen", ["lab", "home"])
def test_color_finds_lever_and_outlet_in_the_station_views(kitchen):
    from dishwash.world.station import make_sim_station

    from conftest import small

    station = make_sim_station(scenario=small(kitchen, cameras=8, width=320, height=240))
    context = station.CreateDefaultContext()
    labels = {n: k for k, n in station.labels().items()}
    seg = ColorSegmenter()
    found = {"outlet": [], "lever": []}
    for cam in station.camera_names:
        rgb = station.GetOutputPort(f"{cam}.rgb_image").Eval(context).data[:, :, :3]
        label = station.GetOutputPort(f"{cam}.label_image").Eval(context).data[:, :, 0]
        for obj, prompt in (("outlet", "the green water outlet"),
                            ("lever", "the blue faucet lever")):
            truth = label == labels[obj]
            if truth.sum() >= 15:
                mask = seg.segment(rgb, prompt)
                found[obj].append((mask & truth).sum() / truth.sum())
    assert len(found["outlet"]) >= 3 and len(found["lever"]) >= 3
    assert np.median(found["outlet"]) > 0.5  # green: nothing else is
    assert np.median(found["lever"]) > 0.3  # the blue tape (its chrome hub is not blue)


def test_segmenter_system(bowl_demo):
    from pydrake.systems.framework import DiagramBuilder

    from dishwash.vision.player import RecordingPlayer, frame_at

    rec = open_recording(bowl_demo)
    builder = DiagramBuilder()
    player = builder.AddSystem(RecordingPlayer(rec))
    prompts = {"outlet": rec.meta.prompts["outlet"], "lever": rec.meta.prompts["lever"]}
    seg = builder.AddSystem(SegmenterSystem(ColorSegmenter(), rec.camera_names, prompts))
    for cam in rec.camera_names:
        builder.Connect(player.GetOutputPort(f"{cam}.rgb_image"),
                        seg.GetInputPort(f"{cam}.rgb_image"))
    builder.Connect(player.GetOutputPort("frame_index"), seg.GetInputPort("frame_index"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    context.SetTime(1.2)
    masks = seg.GetOutputPort("masks").Eval(seg.GetMyContextFromRoot(context))
    assert masks["oracle"] is False
    assert sum(masks[c]["outlet"].sum() for c in rec.camera_names) > 0
    # on two threads (the colour segmenter is thread_safe) as on one
    assert seg._pool is not None
    one = ColorSegmenter()
    for cam in rec.camera_names:
        rgb = rec.read_rgb(cam, frame_at(rec, 1.2))
        expect = one.segment_many(rgb, prompts, camera=cam)
        for obj in prompts:
            np.testing.assert_array_equal(masks[cam][obj], expect[obj])


def test_grounded_sam_fails_clearly_without_weights(tmp_path):
    with pytest.raises(SegmenterError, match="needs its weights"):
        GroundedSamSegmenter(None)
    with pytest.raises(SegmenterError, match="weights missing: groundingdino_swint_ogc.pth"):
        GroundedSamSegmenter(tmp_path)
    for name in GroundedSamSegmenter.FILES:
        (tmp_path / name).write_bytes(b"not really weights")
    with pytest.raises(SegmenterError, match="not installed"):
        GroundedSamSegmenter(tmp_path)


def test_oracle_needs_ground_truth(tmp_path):
    with pytest.raises(SegmenterError, match="labels.json: missing"):
        LabelOracle(tmp_path)
    with pytest.raises(SegmenterError, match="valid: color, label, gsam"):
        make_segmenter("magic")


def test_color_finds_the_shaded_side_of_the_cup():
    """Lit from above, the cup's lower wall is dark yellow (value 30-100); without it the
    cup's model had no lower wall, and the cup was tracked upside down once it was turned."""
    from dishwash.recording.synth import demo_scenario
    from dishwash.world.station import make_sim_station

    from conftest import small

    scenario = demo_scenario(small("lab", cameras=8, width=320, height=240), "wash_cup")
    station = make_sim_station(scenario=scenario)
    context = station.CreateDefaultContext()
    labels = {n: k for k, n in station.labels().items()}
    seg = ColorSegmenter()
    found, outside = [], []
    for cam in station.camera_names:
        rgb = station.GetOutputPort(f"{cam}.rgb_image").Eval(context).data[:, :, :3]
        truth = station.GetOutputPort(f"{cam}.label_image").Eval(context).data[:, :, 0] \
            == labels["cup"]
        if truth.sum() >= 30:
            mask = seg.segment(rgb, "a yellow cup")
            found.append((mask & truth).sum() / truth.sum())
            outside.append((mask & ~truth).sum() / truth.sum())
    assert len(found) >= 6
    assert np.median(found) > 0.8  # 0.73 with the bright range alone
    assert np.median(outside) < 0.02
