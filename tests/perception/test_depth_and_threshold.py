"""RGB-D input (every backbone, NaN depth, odd sizes), the detector's depth argument, and the calibrated
presence threshold: its choice on held-out records and the detector dropping detections below it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cell.core.errors import PerceptionError
from perception.calibrate import choose_threshold
from perception.checkpoint import load_checkpoint, save_checkpoint, store_detection
from perception.detector import GraspDetector
from perception.evaluate import Collected, ImageRecord, summarise
from perception.grasp import Detection, GraspRect
from perception.model import DEPTH_SCALE_M, build_model, depth_channels, resolve_config

TINY = {"mobilenet_v2": 0.25, "vgg16": 0.125, "resnet18": 0.125}
CLASSES = ["background", "cup", "mouse", "stapler"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tiny(backbone: str = "mobilenet_v2", input: str = "rgbd", **extra) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model({"n_classes": 4, "backbone": backbone, "width": TINY[backbone], "input": input,
                        **extra}).eval()


def _depth(h: int, w: int, holes: float = 0.1, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = (0.6 + 0.05 * rng.random((h, w))).astype(np.float32)
    d[rng.random((h, w)) < holes] = np.nan
    d[0, 0], d[0, 1], d[0, 2] = np.inf, 0.0, -1.0  # readings a driver may hand over for "none"
    return d


def test_depth_channels_centre_on_the_median_and_mark_holes() -> None:
    """Depth becomes (d - median) / DEPTH_SCALE_M with 0 and validity 0 at NaN, inf and <= 0; an image without
    any reading gives zeros."""
    d = torch.tensor([[[0.5, 0.6, float("nan")], [0.7, float("inf"), 0.0]]])
    ch = depth_channels(d)
    assert ch.shape == (1, 2, 2, 3)
    np.testing.assert_allclose(ch[0, 1].numpy(), [[1, 1, 0], [1, 0, 0]])
    np.testing.assert_allclose(ch[0, 0].numpy(), [[-0.1 / DEPTH_SCALE_M, 0, 0], [0.1 / DEPTH_SCALE_M, 0, 0]],
                               atol=1e-5)
    empty = depth_channels(torch.full((1, 1, 4, 5), float("nan")))
    assert torch.equal(empty, torch.zeros(1, 2, 4, 5))


@pytest.mark.parametrize("backbone", sorted(TINY))
def test_rgbd_model_runs_every_backbone_at_odd_sizes_with_nan_depth(backbone: str) -> None:
    """An rgbd model of every backbone gives finite, input-sized outputs on random images with NaN holes in
    the depth, and its depth changes the output (the channels are wired in)."""
    model = _tiny(backbone)
    assert model.config["input"] == "rgbd" and model.needs_depth
    x = torch.rand(2, 3, 45, 71)
    depth = torch.from_numpy(np.stack([_depth(45, 71, seed=1), _depth(45, 71, seed=2)]))
    with torch.no_grad():
        out = model(x, torch.tensor([1, 2]), depth_m=depth)
        other = model(x, torch.tensor([1, 2]), depth_m=depth + 0.05 * torch.rand_like(depth))
    assert out["seg_logits"].shape == (2, 4, 45, 71)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert not torch.allclose(out["seg_logits"], other["seg_logits"])


def test_rgbd_model_takes_its_depth_channels_precomputed() -> None:
    """encode(depth_planes=depth_channels(depth)) gives what encode(depth) gives; planes of another size are one
    line."""
    model = _tiny().eval()
    x = torch.rand(1, 3, 45, 71)
    depth = torch.from_numpy(_depth(45, 71, seed=4))[None]
    with torch.no_grad():
        a = model.encode(x, depth)["seg_logits_padded"]
        b = model.encode(x, depth_planes=depth_channels(depth))["seg_logits_padded"]
    assert torch.equal(a, b)
    with pytest.raises(PerceptionError, match=r"depth_planes must be \(B, 2, H, W\) = \(1, 2, 45, 71\)"):
        model.encode(x, depth_planes=torch.zeros(1, 1, 45, 71))
    with pytest.raises(PerceptionError, match="depth_m or its depth_planes, not both"):
        model.encode(x, depth, depth_planes=depth_channels(depth))


def test_rgbd_model_without_depth_says_so_in_one_line() -> None:
    """An rgbd model called without depth, or with depth of another size, raises one PerceptionError line."""
    model = _tiny()
    with pytest.raises(PerceptionError, match=r"RGB-D input \(model.input: rgbd\).*pass depth_m") as e:
        model(torch.rand(1, 3, 32, 32))
    assert "\n" not in str(e.value)
    with pytest.raises(PerceptionError, match=r"depth_m must be \(B, H, W\) = \(1, 32, 32\)"):
        model(torch.rand(1, 3, 32, 32), depth_m=torch.zeros(1, 16, 16))


def test_input_key_defaults_to_rgb_and_rejects_others() -> None:
    """A config without `input` (any written before the key existed) is rgb; an unknown input is refused."""
    assert resolve_config({"n_classes": 3})["input"] == "rgb"
    with pytest.raises(PerceptionError, match=r"model input 'depth' is not one of \['rgb', 'rgbd'\]"):
        resolve_config({"n_classes": 3, "input": "depth"})


def test_detector_takes_depth_and_asks_for_it(tmp_path) -> None:
    """GraspDetector.detect(rgb, depth_m) runs an RGB-D checkpoint at any size (resizing the depth with the
    image); without depth it raises one line naming depth_m; an RGB checkpoint ignores depth."""
    model = _tiny("resnet18")
    save_checkpoint(tmp_path / "rgbd.pt", model=model, class_names=CLASSES, preprocess={"input_width_px": 40})
    det = GraspDetector.from_checkpoint(tmp_path / "rgbd.pt")
    assert det.needs_depth and "RGB-D input" in det.describe()
    rgb = np.random.default_rng(0).integers(0, 255, (61, 83, 3), dtype=np.uint8)
    depth = _depth(61, 83)
    found, labels = det.detect_with_labels(rgb, None, 3, depth_m=depth)
    assert labels.shape == (61, 83)
    assert all(d.mask.shape == (61, 83) for d in found)
    assert [d.class_name for d in det.detect(rgb, depth)] == [d.class_name for d in found]
    with pytest.raises(PerceptionError, match="pass depth_m") as e:
        det.detect(rgb)
    assert "\n" not in str(e.value)
    with pytest.raises(PerceptionError, match=r"depth_m must be an \(H, W\) float array"):
        det.detect(rgb, depth[:10])
    rgb_det = GraspDetector(_tiny("resnet18", input="rgb"), CLASSES)
    assert not rgb_det.needs_depth
    assert [d.class_name for d in rgb_det.detect(rgb, depth)] == [d.class_name for d in rgb_det.detect(rgb)]
    # The form before depth existed: a class name in second place is the target.
    a, b = rgb_det.detect(rgb, "cup"), rgb_det.detect(rgb, target="cup")
    assert [(d.class_name, d.grasp) for d in a] == [(d.class_name, d.grasp) for d in b]


def test_at_input_size_resizes_colour_by_area_and_planes_by_nearest(tmp_path) -> None:
    """What the network sees of a frame of another width: colour averaged, a mask and depth picked (no class or
    height invented between an object and the table); a frame already that wide, and None planes, as they are."""
    save_checkpoint(tmp_path / "c.pt", model=_tiny("resnet18"), class_names=CLASSES, preprocess={"input_width_px": 40})
    det = GraspDetector.from_checkpoint(tmp_path / "c.pt")
    rgb = np.zeros((60, 80, 3), np.uint8)
    rgb[:, 1::2] = 200  # columns alternate 0 / 200: averaged in pairs to 100
    mask = np.zeros((60, 80), np.uint8)
    mask[:, 40:] = 3
    depth = np.where(mask > 0, 0.55, 0.6).astype(np.float32)
    small, m, d, none = det.at_input_size(rgb, mask, depth, None)
    assert small.shape == (30, 40, 3) and np.all(small == 100)
    assert m.shape == d.shape == (30, 40) and set(np.unique(m)) == {0, 3}
    assert set(np.unique(d)) == {np.float32(0.55), np.float32(0.6)}
    assert none is None
    same = det.at_input_size(small, m)
    assert same[0] is small and same[1] is m
    # The height is rounded as the frame's scale gives it: 480 x (166 / 640) = 124.5 -> 125 px.
    save_checkpoint(tmp_path / "o.pt", model=_tiny("resnet18"), class_names=CLASSES, preprocess={"input_width_px": 166})
    (odd,) = GraspDetector.from_checkpoint(tmp_path / "o.pt").at_input_size(np.zeros((480, 640, 3), np.uint8))
    assert odd.shape == (125, 166, 3)


# --- the presence threshold ------------------------------------------------------------------------------
def _det(name: str, presence: float) -> Detection:
    return Detection(name, 0.9, np.zeros((2, 2), bool), GraspRect(1, 1, 0, 4, 2), (), presence)


def _records(false_presence: list[list[tuple[str, float]]], true_presence: float = 0.97) -> Collected:
    """One image per entry, each holding a cup (detected at `true_presence`, correctly) plus the given false
    detections of absent classes."""
    truth = GraspRect(1, 1, 0, 4, 2)
    records = []
    for i, extra in enumerate(false_presence):
        dets = [_det("cup", true_presence)] + [_det(n, v) for n, v in extra]
        records.append(ImageRecord(f"img{i}", dets, {1: [truth]}, {1}, {1: truth}))
    return Collected(class_names=list(CLASSES), records=records)


def test_threshold_is_the_smallest_meeting_the_false_detection_target() -> None:
    """On 200 images (2 false detections allowed at 1 per 100) with false presences 0.5..0.9 the threshold lands
    just above the third-highest, keeps every true detection, and the rates follow."""
    falses = [[("mouse", v)] for v in (0.5, 0.6, 0.7, 0.8, 0.9)] + [[] for _ in range(195)]
    cal = choose_threshold(_records(falses), 1.0)
    assert cal.presence_threshold == pytest.approx(0.7) and cal.presence_threshold > 0.7
    assert cal.images == 200 and cal.false_per_100_images_before == pytest.approx(2.5)
    assert cal.false_per_100_images == pytest.approx(1.0) and cal.recall == cal.recall_before == 1.0
    assert cal.worst_class == "mouse"
    # Stricter: no false detection at all -> above the highest, and true detections below it are lost.
    strict = choose_threshold(_records(falses, true_presence=0.85), 0.0)
    assert strict.presence_threshold == pytest.approx(0.9) and strict.recall == 0.0
    # No false detection anywhere: nothing needs dropping.
    assert choose_threshold(_records([[] for _ in range(10)])).presence_threshold is None


def test_threshold_meets_the_target_per_class_too() -> None:
    """A class absent from few images gets the same guard: 2 false staplers on the 100 images without one
    (1 per 100 allowed) push the threshold above the higher stapler, though the overall rate would allow it."""
    falses = [[("stapler", 0.8)], [("stapler", 0.6)]] + [[] for _ in range(98)]
    recs = _records(falses)
    for _ in range(300):  # images holding a stapler: they add to the overall count, not to the stapler's
        truth = GraspRect(1, 1, 0, 4, 2)
        recs.records.append(ImageRecord("s", [_det("cup", 0.97)], {1: [truth]}, {1, 3}, {1: truth}))
    cal = choose_threshold(recs, 1.0)
    assert cal.presence_threshold == pytest.approx(0.6) and cal.presence_threshold > 0.6
    assert cal.false_per_100_images == pytest.approx(100 / 400)


def test_threshold_needs_masks_and_absent_classes() -> None:
    """Without masks, or when every image holds every class, there is nothing to count: one clear error."""
    recs = _records([[] for _ in range(3)])
    for r in recs.records:
        r.present = None
    with pytest.raises(PerceptionError, match="ground-truth masks"):
        choose_threshold(recs)
    recs = _records([[] for _ in range(3)])
    for r in recs.records:
        r.present = {1, 2, 3}
    with pytest.raises(PerceptionError, match="lack some class"):
        choose_threshold(recs)


def test_summary_counts_false_detections_at_the_threshold() -> None:
    """summarise reports false detections per 100 images and per class at the threshold, and the figures
    without it beside them."""
    falses = [[("mouse", 0.6), ("stapler", 0.95)], [("mouse", 0.9)]] + [[] for _ in range(8)]
    res = summarise(_records(falses), 0.8)
    fd, raw = res["false_detections"], res["false_detections_without_threshold"]
    assert (fd["count"], fd["images"], fd["per_100_images"]) == (2, 10, pytest.approx(20.0))
    assert fd["per_class"]["mouse"] == {"images_without": 10, "count": 1, "per_100_images": pytest.approx(10.0)}
    assert raw["count"] == 3 and res["accuracy"] == 1.0 and res["recall"] == 1.0
    assert res["presence_threshold"] == 0.8
    assert "false_detections_without_threshold" not in summarise(_records(falses), None)
    strict = summarise(_records(falses), 0.99)
    assert strict["recall"] == 0.0 and strict["accuracy"] == 0.0 and strict["image_accuracy"] == 0.0
    # ... and the accuracy every detection would have had, beside it.
    assert strict["accuracy_without_threshold"] == strict["image_accuracy_without_threshold"] == 1.0
    assert set(strict["per_class_accuracy_without_threshold"].values()) == {1.0}


def test_a_summary_of_scenes_without_class_objects_is_their_false_detections() -> None:
    """Images whose masks hold no class object give no accuracy (None) and their false detections; images whose
    masks hold objects but no grasp of one are refused in one line, as data without masks is."""
    recs = Collected(class_names=list(CLASSES), records=[
        ImageRecord(f"e{i}", [_det("mouse", 0.9)] if i < 2 else [], {}, set(), {}) for i in range(10)])
    res = summarise(recs, 0.5)
    assert res["n_pairs"] == 0 and res["accuracy"] is None and res["recall"] is None and res["baseline"] is None
    assert res["false_detections"]["count"] == 2 and res["false_detections"]["per_100_images"] == pytest.approx(20.0)
    assert summarise(recs, 0.95)["false_detections"]["count"] == 0
    assert res["false_detections_without_threshold"]["count"] == 2
    recs.records[3].present = {1}  # a cup in the mask, no grasp owned by it
    with pytest.raises(PerceptionError, match="masks hold class objects, but no grasp rectangle belongs to one"):
        summarise(recs, 0.5)
    for r in recs.records:
        r.present = None
    with pytest.raises(PerceptionError, match="no ground-truth grasp owned by an object class"):
        summarise(recs, 0.5)


def test_detector_drops_detections_below_the_stored_threshold(tmp_path) -> None:
    """A checkpoint's stored threshold makes the detector drop objects whose presence (the mean probability of
    their class over their mask) is below it; an old checkpoint without one reports them all and says so."""
    model = _tiny("resnet18", input="rgb")
    with torch.no_grad():  # every pixel a mouse, with probability e^2 / (e^2 + 3) = 0.711 everywhere
        model.seg_head[-1].weight.zero_()
        model.seg_head[-1].bias.copy_(torch.tensor([0.0, 0.0, 2.0, 0.0]))
    path = save_checkpoint(tmp_path / "c.pt", model=model, class_names=CLASSES)
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    old = GraspDetector.from_checkpoint(path)
    assert old.presence_threshold is None and "no presence threshold" in old.describe()
    found = old.detect(rgb)
    p_mouse = math.exp(2) / (math.exp(2) + 3)
    assert [d.class_name for d in found] == ["mouse"] and found[0].presence == pytest.approx(p_mouse, rel=1e-5)
    store_detection(path, {"presence_threshold": 0.75, "images": 300, "max_false_per_100_images": 1.0})
    assert load_checkpoint(path)["state_dict"].keys() == model.state_dict().keys()  # the rest is kept
    strict = GraspDetector.from_checkpoint(path)
    assert strict.detect(rgb) == [] and strict.detect(rgb, target="mouse") == []
    assert "presence threshold 0.750, chosen on 300 images" in strict.describe()
    assert [d.class_name for d in strict.without_threshold().detect(rgb)] == ["mouse"]
    store_detection(path, {"presence_threshold": 0.7})
    assert [d.class_name for d in GraspDetector.from_checkpoint(path).detect(rgb)] == ["mouse"]


def test_a_checkpoint_from_before_the_input_key_stays_compatible(tmp_path) -> None:
    """A checkpoint whose model config predates `input` loads as an RGB model and passes the architecture check
    that resuming and --init make against a config that now says input: rgb."""
    from perception.checkpoint import check_compatible

    model = _tiny("mobilenet_v2", input="rgb")
    path = save_checkpoint(tmp_path / "old.pt", model=model, class_names=CLASSES)
    ck = load_checkpoint(path)
    del ck["model_config"]["input"]
    torch.save(ck, path)
    check_compatible(load_checkpoint(path), expected_config=model.config)
    assert not GraspDetector.from_checkpoint(path).needs_depth
    with pytest.raises(PerceptionError, match=r"input: checkpoint 'rgb' vs expected 'rgbd'"):
        check_compatible(load_checkpoint(path), expected_config={**model.config, "input": "rgbd"})



def test_storing_a_threshold_in_an_unwritable_place_is_one_line(tmp_path, monkeypatch) -> None:
    """A checkpoint whose folder cannot be written (an installed package) gives one PerceptionError line saying
    to copy it, and the file is left as it was."""
    import tempfile

    path = save_checkpoint(tmp_path / "c.pt", model=_tiny("mobilenet_v2", input="rgb"), class_names=CLASSES)
    before = path.read_bytes()

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(PerceptionError, match="Permission denied\\); copy the checkpoint somewhere writable") as e:
        store_detection(path, {"presence_threshold": 0.8})
    assert "\n" not in str(e.value) and path.read_bytes() == before
