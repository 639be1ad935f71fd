"""The attention grasp network: shapes, the attention gate, target encoding, loss, detector inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as nnf

from cell.core.errors import PerceptionError
from perception.detector import GraspDetector
from perception.grasp import GraspRect
from perception.loss import angle_cross_entropy, grasp_net_loss
from perception.model import VARIANTS, AttentionGraspNet, build_model, resolve_config
from perception.targets import best_grasp_on_class, decode_grasp_maps, encode_grasps, grasp_owners

TINY = {"mobilenet_v2": 0.25, "vgg16": 0.125, "resnet18": 0.125}
CLASSES = ["background", "cup", "mouse", "stapler"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tiny(variant: str = "both_c3", backbone: str = "mobilenet_v2") -> AttentionGraspNet:
    torch.manual_seed(0)
    return build_model(
        {"n_classes": 4, "variant": variant, "backbone": backbone, "width": TINY[backbone]}
    ).eval()


@pytest.mark.parametrize("backbone", sorted(TINY))
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_output_shapes_at_odd_size(variant: str, backbone: str) -> None:
    """Every Table I variant and backbone gives input-sized segmentation and ceil(H/s) x ceil(W/s) grasp maps."""
    model = _tiny(variant, backbone)
    x = torch.rand(2, 3, 67, 93)
    with torch.no_grad():
        out = model(x, torch.tensor([1, 3]))
    s = model.grasp_stride
    h, w = math.ceil(67 / s), math.ceil(93 / s)
    assert s == (16 if variant == "both_c4" else 8)
    assert out["seg_logits"].shape == (2, 4, 67, 93)
    assert out["grasp_offsets"].shape == (2, 4, h, w)
    assert out["angle_logits"].shape == (2, 19, h, w)
    assert out["score_logits"].shape == (2, 1, h, w)
    assert out["attention"].shape == (2, 1, h, w)
    assert all(torch.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize(("h", "w"), [(240, 240), (240, 320), (320, 320), (256, 352), (67, 93)])
def test_padding_follows_the_image_on_the_right_and_at_the_bottom(h: int, w: int) -> None:
    """Whatever the size, at least 16 padded rows and columns follow the image, as after a 240 px training
    crop (padded to 256): a 320x240 frame padded to 320 wide let the shipped family checkpoint paint an
    object along its right edge in every image."""
    model = _tiny()
    with torch.no_grad():
        enc = model.encode(torch.rand(1, 3, h, w))
    hp, wp = enc["padded"]
    assert enc["size"] == (h, w)
    assert hp % 32 == 0 and wp % 32 == 0
    assert hp - h >= 16 and wp - w >= 16
    assert hp - h < 48 and wp - w < 48  # no more than the next multiple of 32 after the margin
    s = model.grasp_stride
    assert enc["features"].shape[-2:] == (hp // s, wp // s)  # the network was given the padded frame
    if (h, w) == (240, 240):
        assert (hp, wp) == (256, 256)  # the training crop's frame is what it was


@pytest.mark.parametrize("rgbd", [False, True])
def test_seg_flip_averages_the_mirror_images_segmentation_and_keeps_the_images_features(rgbd: bool) -> None:
    """encode(seg_flip=True): over the image, the mean of its own logits and those of its mirror image
    segmented alone, mirrored back (the padding after each image, not before the mirrored one); the padding's
    logits and the grasp features are the image's own. predict(seg_flip=True) segments with that mean."""
    torch.manual_seed(1)
    model = build_model({"n_classes": 4, "variant": "both_c3", "backbone": "mobilenet_v2", "width": 0.25,
                         "input": "rgbd" if rgbd else "rgb"}).eval()
    x = torch.rand(2, 3, 67, 93)
    depth = 0.5 + 0.2 * torch.rand(2, 67, 93) if rgbd else None
    with torch.no_grad():
        plain = model.encode(x, depth)
        mirrored = model.encode(torch.flip(x, dims=[-1]), None if depth is None else torch.flip(depth, dims=[-1]))
        both = model.encode(x, depth, seg_flip=True)
    a, m, b = plain["seg_logits_padded"], mirrored["seg_logits_padded"], both["seg_logits_padded"]
    expect = 0.5 * (a[:, :, :67, :93] + torch.flip(m[:, :, :67, :93], dims=[-1]))
    assert b.shape == a.shape and torch.allclose(b[:, :, :67, :93], expect, atol=1e-5)
    assert not torch.allclose(b[:, :, :67, :93], a[:, :, :67, :93], atol=1e-3)  # the mirror image counts
    assert torch.equal(b[:, :, 67:], a[:, :, 67:]) and torch.equal(b[:, :, :, 93:], a[:, :, :, 93:])
    assert torch.allclose(both["features"], plain["features"], atol=1e-5)
    with torch.no_grad():
        _, labels = model.predict(x, depth_m=depth, return_labels=True, seg_flip=True)
    assert torch.equal(labels, expect.argmax(1))


def test_predict_takes_no_grasp_from_cells_in_the_padding() -> None:
    """Grasp cells wholly in the padding after the image were never trained: `predict` ranks only the
    cells over the image, even when a padded cell scores higher and points its centre back inside."""
    model = _tiny("fusion_c3")  # no attention, so the padded cells see features
    h, w = math.ceil(64 / model.grasp_stride), math.ceil(96 / model.grasp_stride)

    def scores(_module, _inputs, out):
        out = torch.zeros_like(out)  # the image's cells: graspable with probability 0.5
        out[..., h:, :] = 50.0
        out[..., :, w:] = 50.0
        return out

    def offsets(_module, _inputs, out):
        out = out.clone()
        out[:, 0, :, w:] = -1.0  # the centre one stride to the left: inside the image
        out[:, 1, h:, :] = -1.0
        return out

    hooks = [model.score_out.register_forward_hook(scores), model.offset_out.register_forward_hook(offsets)]
    try:
        found = model.predict(torch.rand(1, 3, 64, 96))[0]
    finally:
        for hook in hooks:
            hook.remove()
    assert found
    assert all(o.score < 0.9 for o in found), [o.score for o in found]


def test_variants_match_table_one() -> None:
    """The named variants switch attention and grasp level as the paper's Table I rows."""
    got = {
        name: (
            resolve_config({"n_classes": 3, "variant": name})["attention"],
            resolve_config({"n_classes": 3, "variant": name})["grasp_level"],
        )
        for name in VARIANTS
    }
    assert got == {
        "baseline_f3": (False, "F3"),
        "attention_f3": (True, "F3"),
        "fusion_c3": (False, "C3"),
        "both_c4": (True, "C4"),
        "both_c3": (True, "C3"),
    }
    assert resolve_config({"n_classes": 3})["grasp_level"] == "C3"  # both_c3 is the default


def test_config_round_trip_and_errors() -> None:
    """from_config(model.config) rebuilds the same architecture; bad keys and values name the problem."""
    model = _tiny("both_c4")
    again = AttentionGraspNet.from_config(model.config)
    assert again.config == model.config
    assert [k for k, _ in again.state_dict().items()] == [k for k, _ in model.state_dict().items()]
    with pytest.raises(PerceptionError, match="unknown model config keys"):
        resolve_config({"n_classes": 3, "colour": "red"})
    with pytest.raises(PerceptionError, match="unknown backbone"):
        resolve_config({"n_classes": 3, "backbone": "vgg19"})
    with pytest.raises(PerceptionError, match="unknown model variant"):
        resolve_config({"n_classes": 3, "variant": "both_c2"})
    with pytest.raises(PerceptionError, match="drop one of them"):
        resolve_config({"n_classes": 3, "variant": "both_c3", "attention": False})
    with pytest.raises(TypeError):
        AttentionGraspNet(4)  # keyword-only


def _noise_outside_hook(model: AttentionGraspNet, keep: torch.Tensor, scale: float):
    """Forward hook on the pre-attention grasp features adding noise where ``keep`` (B, 1, h, w) is 0,
    and on the padding after the image (the features cover the padded frame)."""
    gen = torch.Generator().manual_seed(1)

    def hook(_module, _inputs, output):
        noise = torch.randn(output.shape, generator=gen) * scale
        k = nnf.pad(keep, (0, output.shape[-1] - keep.shape[-1], 0, output.shape[-2] - keep.shape[-2]))
        return output + noise * (1.0 - k)

    return model.grasp_features.register_forward_hook(hook)


def test_attention_masks_features_outside_target() -> None:
    """With attention, grasp outputs ignore any change of the grasp-level features outside the target mask."""
    model = _tiny("both_c3")
    x = torch.rand(1, 3, 64, 96)
    mask = torch.zeros(1, 64, 96)
    mask[:, 20:44, 30:70] = 1.0
    with torch.no_grad():
        ref = model(x, attention_mask=mask)
        keep = ref["attention"]
        assert 0 < keep.sum() < keep.numel()
        handle = _noise_outside_hook(model, keep, scale=10.0)
        try:
            noisy = model(x, attention_mask=mask)
        finally:
            handle.remove()
        inside = _noise_outside_hook(model, torch.zeros_like(keep), scale=10.0)  # noise everywhere
        try:
            changed = model(x, attention_mask=mask)
        finally:
            inside.remove()
    for key in ("grasp_offsets", "angle_logits", "score_logits"):
        assert torch.equal(noisy[key], ref[key]), key
        assert not torch.allclose(changed[key], ref[key]), key


def test_no_attention_variant_sees_outside_features() -> None:
    """Without attention (fusion_c3) the same outside-mask change does move the grasp outputs (control)."""
    model = _tiny("fusion_c3")
    x = torch.rand(1, 3, 64, 96)
    keep = torch.zeros(1, 1, 8, 12)
    keep[:, :, 2:6, 4:9] = 1.0
    with torch.no_grad():
        ref = model(x)
        handle = _noise_outside_hook(model, keep, scale=10.0)
        try:
            noisy = model(x)
        finally:
            handle.remove()
    assert not torch.allclose(noisy["score_logits"], ref["score_logits"])


def test_attention_uses_predicted_mask_of_target_class() -> None:
    """Without an override the attention is (argmax == target class) max-pooled to the grasp grid."""
    model = _tiny("both_c3")
    with torch.no_grad():
        head = model.seg_head[-1]
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.0, -5.0, -5.0, -5.0]))
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        out = model(x, torch.tensor([2]))
        assert out["attention"].sum() == 0  # class 2 is predicted nowhere
        model.seg_head[-1].bias.copy_(torch.tensor([0.0, -5.0, 5.0, -5.0]))
        out = model(x, torch.tensor([2]))
        assert out["attention"].min() == 1  # class 2 everywhere


def _perfect_maps(grasps: list[GraspRect], h: int, w: int, stride: int, ref: float):
    enc = encode_grasps(grasps, height=h, width=w, stride=stride, size_ref_px=ref)
    offsets = torch.from_numpy(enc["offsets"])
    angle_logits = torch.full((19, *enc["angle"].shape), -10.0)
    pos = torch.from_numpy(enc["positive"])
    cls = torch.from_numpy(enc["angle"]).clamp(min=0)
    angle_logits.scatter_(0, cls[None], torch.where(pos, 10.0, -10.0)[None].float())
    score_logits = torch.where(pos, 5.0, -5.0).float()
    return enc, offsets, angle_logits, score_logits


def test_encode_decode_round_trip() -> None:
    """Decoding ideal network outputs built from the encoded targets gives back each ground-truth grasp."""
    grasps = [
        GraspRect(40.3, 22.7, math.radians(30), 24.0, 10.0),
        GraspRect(101.2, 60.9, math.radians(-80), 30, 12),
    ]
    enc, offsets, angle_logits, score_logits = _perfect_maps(grasps, 80, 120, 8, 32.0)
    assert enc["positive"].sum() >= 2
    assert (enc["angle"] >= 0).sum() == enc["positive"].sum()
    labels = torch.zeros(80, 120, dtype=torch.long)
    labels[10:35, 25:55] = 1
    labels[45:75, 85:115] = 2
    dec = decode_grasp_maps(offsets, angle_logits, score_logits, stride=8, size_ref_px=32.0)
    for cls, truth in zip((1, 2), grasps, strict=True):
        score, rect = best_grasp_on_class(dec, labels, cls)
        assert score > 0.99
        assert rect.x == pytest.approx(truth.x, abs=1e-3) and rect.y == pytest.approx(truth.y, abs=1e-3)
        assert rect.opening_px == pytest.approx(truth.opening_px, rel=1e-4)
        assert rect.jaw_px == pytest.approx(truth.jaw_px, rel=1e-4)
        assert abs(rect.angle_deg - truth.angle_deg) <= 5.0 + 1e-6
    assert best_grasp_on_class(dec, labels, 3) is None


def test_most_confident_cell_wins_when_sigmoids_saturate() -> None:
    """Two cells whose sigmoid rounds to 1.0 in float32: the one with the larger logit is chosen, not
    the first in raster order."""
    h, w, stride = 4, 4, 8
    offsets = torch.zeros(4, h, w)
    angle_logits = torch.zeros(19, h, w)
    score_logits = torch.full((1, h, w), -20.0)
    score_logits[0, 0, 0], score_logits[0, 2, 3] = 30.0, 40.0
    dec = decode_grasp_maps(offsets, angle_logits, score_logits[0], stride=stride, size_ref_px=32.0)
    assert float(dec["score"][0]) == float(dec["score"][2 * w + 3]) == 1.0
    labels = torch.ones(h * stride, w * stride, dtype=torch.long)
    _, rect = best_grasp_on_class(dec, labels, 1)
    assert (rect.x, rect.y) == (3.5 * stride, 2.5 * stride)


def test_grasp_owner_is_mask_class_at_centre() -> None:
    """A grasp belongs to the object under its centre; one centred on background goes to the covering object."""
    mask = np.zeros((50, 50), np.uint8)
    mask[5:20, 5:20] = 1
    mask[30:45, 30:45] = 2
    grasps = [GraspRect(10, 10, 0.0, 8, 4), GraspRect(40, 40, 0.0, 8, 4), GraspRect(27, 37, 0.0, 10, 4)]
    assert grasp_owners(mask, grasps) == [1, 2, 2]
    assert grasp_owners(mask, grasps, [2, 0, 0]) == [2, 2, 2]  # a known owner is kept


def test_angle_loss_pools_equivalent_end_classes() -> None:
    """Classes 0 (-90 deg) and 18 (+90 deg) are one grasp: either target gives the same, pooled loss."""
    logits = torch.randn(5, 19)
    a = angle_cross_entropy(logits, torch.zeros(5, dtype=torch.long))
    b = angle_cross_entropy(logits, torch.full((5,), 18, dtype=torch.long))
    assert torch.allclose(a, b)
    plain = torch.nn.functional.cross_entropy(logits, torch.full((5,), 7, dtype=torch.long), reduction="none")
    assert torch.allclose(angle_cross_entropy(logits, torch.full((5,), 7, dtype=torch.long)), plain)


def test_loss_weights_grasp_terms_by_half() -> None:
    """The total loss is L_seg + 0.5 * (smooth-L1 + angle CE + score CE), all finite and non-negative."""
    model = _tiny("both_c3").train()
    x = torch.rand(2, 3, 64, 64)
    out = model(x, torch.tensor([1, 2]))
    grasps = [GraspRect(30, 30, 0.3, 20, 8)]
    enc = encode_grasps(grasps, height=64, width=64, stride=8, size_ref_px=32.0)
    targets = {
        "mask": torch.zeros(2, 64, 64, dtype=torch.long),
        "score": torch.from_numpy(enc["score"])[None].repeat(2, 1, 1),
        "offsets": torch.from_numpy(enc["offsets"])[None].repeat(2, 1, 1, 1),
        "angle": torch.from_numpy(enc["angle"])[None].repeat(2, 1, 1),
    }
    total, parts = grasp_net_loss(out, targets)
    assert all(v >= 0 and math.isfinite(v) for v in parts.values())
    assert parts["total"] == pytest.approx(
        parts["seg"] + 0.5 * (parts["reg"] + parts["angle"] + parts["score"]), rel=1e-5
    )
    total.backward()
    assert model.grasp_head[0][0].weight.grad is not None


def test_split_negatives_weigh_the_object_apart_from_the_background() -> None:
    """With split_negatives, a wrongly confident cell on the target object costs as much as all the
    background cells together, instead of one cell's share among them."""
    h = w = 8
    score = torch.zeros(1, h, w)
    score[0, 2, 2] = 1.0  # the one labelled grasp
    logits = torch.full((1, 1, h, w), -8.0)
    logits[0, 0, 2, 2] = 8.0
    logits[0, 0, 2, 4] = 6.0  # on the object, no grasp: a hard negative the head gets wrong
    att = torch.zeros(1, h * 8, w * 8)
    att[:, 8:32, 8:48] = 1.0  # the target object covers cells (1..3, 1..5)
    outputs = {
        "seg_logits": torch.zeros(1, 2, h * 8, w * 8),
        "grasp_offsets": torch.zeros(1, 4, h, w),
        "angle_logits": torch.zeros(1, 19, h, w),
        "score_logits": logits,
    }
    targets = {"mask": torch.zeros(1, h * 8, w * 8, dtype=torch.long), "score": score,
               "offsets": torch.zeros(1, 4, h, w), "angle": torch.zeros(1, h, w, dtype=torch.long),
               "attention_mask": att}
    _, pooled = grasp_net_loss(outputs, targets)
    _, split = grasp_net_loss(outputs, targets, split_negatives=True)
    # Pooled: the hard cell is 1 of 63 negatives; split: 1 of the 14 negatives on the object.
    assert split["score"] > 2.5 * pooled["score"]
    del targets["attention_mask"]
    with pytest.raises(PerceptionError, match="attention_mask"):
        grasp_net_loss(outputs, targets, split_negatives=True)


# Segmentation-loss cases: 64 pixels in a row, every one called background confidently (logit 4 against 0),
# pixel 0 an object (missed), pixel 1 unknown (255); grasp maps empty.
SEG_MISS, SEG_HIT = float(nnf.softplus(torch.tensor(4.0))), float(nnf.softplus(torch.tensor(-4.0)))


def _seg_case() -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    n = 64
    logits = torch.zeros(1, 2, 1, n)
    logits[0, 0] = 4.0
    mask = torch.zeros(1, 1, n, dtype=torch.long)
    mask[0, 0, 0] = 1
    mask[0, 0, 1] = 255
    outputs = {"seg_logits": logits, "grasp_offsets": torch.zeros(1, 4, 1, 8),
               "angle_logits": torch.zeros(1, 19, 1, 8), "score_logits": torch.zeros(1, 1, 1, 8)}
    targets = {"mask": mask, "score": torch.zeros(1, 1, 8), "offsets": torch.zeros(1, 4, 1, 8),
               "angle": torch.zeros(1, 1, 8, dtype=torch.long)}
    return outputs, targets


def test_seg_object_weight_counts_object_pixels_more() -> None:
    """seg_object_weight w: the weighted mean of the pixels' cross-entropy with object pixels counted w
    times; an object missed on 1 pixel in 64 then costs about w times more; w = 1 is the plain loss."""
    outputs, targets = _seg_case()  # one object pixel missed, one unknown pixel (no loss at all)
    miss, hit = SEG_MISS, SEG_HIT
    _, plain = grasp_net_loss(outputs, targets)
    _, same = grasp_net_loss(outputs, targets, seg_object_weight=1.0)
    _, weighted = grasp_net_loss(outputs, targets, seg_object_weight=5.0)
    assert plain["seg"] == pytest.approx((miss + 62 * hit) / 63, rel=1e-5) and same["seg"] == plain["seg"]
    assert weighted["seg"] == pytest.approx((5 * miss + 62 * hit) / 67, rel=1e-5)
    assert weighted["seg"] > 3 * plain["seg"]


def test_seg_hard_fraction_averages_the_hardest_pixels_only() -> None:
    """seg_hard_fraction f: the mean cross-entropy of the hardest f of the known pixels; a background pixel
    mistaken for an object then weighs as much as a missed object pixel, and the easy table drops out."""
    outputs, targets = _seg_case()  # one object pixel missed; the unknown pixel is not counted in the fraction
    logits = outputs["seg_logits"]
    logits[0, 0, 0, 2] = -4.0  # ... and one table pixel called an object
    miss, hit = SEG_MISS, SEG_HIT
    _, plain = grasp_net_loss(outputs, targets)
    # ceil(0.047 * 63) = 3 of the 63 known pixels (4 if the unknown pixel were counted in the fraction).
    _, hard = grasp_net_loss(outputs, targets, seg_hard_fraction=0.047)
    assert plain["seg"] == pytest.approx((2 * miss + 61 * hit) / 63, rel=1e-5)
    assert hard["seg"] == pytest.approx((2 * miss + hit) / 3, rel=1e-5)
    # With an object weight too, the kept pixels are averaged with it: the missed object pixel counts 5 times.
    _, both = grasp_net_loss(outputs, targets, seg_hard_fraction=0.047, seg_object_weight=5.0)
    assert both["seg"] == pytest.approx((5 * miss + miss + hit) / 7, rel=1e-5)
    # Gradient reaches only the pixels kept: the two mistakes and one of the easy ones.
    logits.requires_grad_(True)
    total, _ = grasp_net_loss({**outputs, "seg_logits": logits}, targets, seg_hard_fraction=0.047)
    total.backward()
    assert int((logits.grad.abs().sum(1) > 0).sum()) == 3 and float(logits.grad[0, :, 0, 2].abs().sum()) > 0
    with pytest.raises(PerceptionError, match="seg_hard_fraction"):
        grasp_net_loss(outputs, targets, seg_hard_fraction=0.0)


def _background_only(model: AttentionGraspNet) -> AttentionGraspNet:
    with torch.no_grad():
        model.seg_head[-1].weight.zero_()
        model.seg_head[-1].bias.copy_(torch.tensor([10.0, -10.0, -10.0, -10.0]))
    return model


def test_empty_scene_gives_no_detections() -> None:
    """A scene where no pixel is segmented as an object yields [] with or without a target."""
    det = GraspDetector(_background_only(_tiny("both_c3")), CLASSES)
    rgb = np.full((67, 93, 3), 120, np.uint8)
    assert det.detect(rgb) == []
    assert det.detect(rgb, target="cup") == []


def test_detect_returns_one_grasp_per_present_class() -> None:
    """A scene segmented as one class everywhere gives exactly one detection of that class, inside the image."""
    model = _tiny("both_c3")
    with torch.no_grad():
        model.seg_head[-1].weight.zero_()
        model.seg_head[-1].bias.copy_(torch.tensor([-10.0, -10.0, 10.0, -10.0]))
    det = GraspDetector(model, CLASSES)
    rgb = np.random.default_rng(0).integers(0, 255, (67, 93, 3), dtype=np.uint8)
    found = det.detect(rgb)
    assert [d.class_name for d in found] == ["mouse"]
    d = found[0]
    assert d.mask.shape == (67, 93) and d.mask.dtype == bool and d.mask.all()
    assert 0 <= d.grasp.x < 93 and 0 <= d.grasp.y < 67 and 0.0 <= d.score <= 1.0
    assert det.detect(rgb, target="cup") == []
    assert [d.class_name for d in det.detect(rgb, target="mouse")] == ["mouse"]


def test_detector_rejects_bad_inputs() -> None:
    """Wrong image shape or dtype and unknown targets raise PerceptionError naming what was expected."""
    det = GraspDetector(_tiny("both_c3"), CLASSES)
    with pytest.raises(PerceptionError, match=r"\(H, W, 3\) uint8"):
        det.detect(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(PerceptionError, match=r"\(H, W, 3\) uint8"):
        det.detect(np.zeros((32, 32), np.uint8))
    with pytest.raises(PerceptionError, match=r"\(H, W, 3\) uint8"):
        det.detect(np.zeros((32, 32, 4), np.uint8))
    with pytest.raises(PerceptionError, match=r"unknown target class 'spoon'.*'cup', 'mouse', 'stapler'"):
        det.detect(np.zeros((32, 32, 3), np.uint8), target="spoon")
    with pytest.raises(PerceptionError, match="unknown target class 'background'"):
        det.detect(np.zeros((32, 32, 3), np.uint8), target="background")
    with pytest.raises(PerceptionError, match="3 class names given for a model with n_classes=4"):
        GraspDetector(_tiny("both_c3"), CLASSES[:3])


def test_batchnorm_folding_keeps_outputs() -> None:
    """The detector's BatchNorm-folded copy computes the same maps as the model, and leaves the model intact."""
    model = _tiny("both_c3", "resnet18")
    for m in model.modules():  # non-trivial running statistics
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    det = GraspDetector(model, CLASSES)
    x = torch.rand(1, 3, 67, 93)
    with torch.no_grad():
        a = model(x, torch.tensor([1]))
        b = det.model(x, torch.tensor([1]))
    for key in ("seg_logits", "grasp_offsets", "angle_logits", "score_logits"):
        assert torch.allclose(a[key], b[key], atol=1e-4, rtol=1e-4), key
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    # On the CPU the detector's copy holds channels-last weights (faster convolutions), the model its own.
    conv = next(m for m in det.model.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    assert next(m for m in model.modules() if isinstance(m, torch.nn.Conv2d)).weight.is_contiguous()
