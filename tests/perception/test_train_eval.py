"""Training, checkpoints, the detector and evaluation, end to end on tiny data (CPU)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

import perception.train as train_mod
from cell.core.errors import ConfigError, PerceptionError
from perception.checkpoint import (
    OBJECT_ID_SPELLING,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
    store_detection,
)
from perception.config import TrainConfig
from perception.datasets.common import Sample
from perception.datasets.cornell import CornellDataset
from perception.detector import Detection, GraspDetector
from perception.evaluate import evaluate
from perception.grasp import GraspRect
from perception.model import build_model
from perception.train import GraspTrainingSet, lr_factor, train
from tests.perception.writers import write_cornell, write_garbage

CLASSES = ["background", "red", "blue"]
TINY_CFG = {"backbone": "mobilenet_v2", "width": 0.25, "variant": "both_c3"}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class ListDataset:
    """A list of Samples with class names: the dataset protocol train/evaluate use."""

    def __init__(self, samples: list[Sample], class_names: list[str]) -> None:
        self.samples = samples
        self.class_names = list(class_names)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> Sample:
        return self.samples[i]


def _scenes(n: int = 4, size: int = 64, seed: int = 0) -> list[Sample]:
    """Two boxes per image (red = class 1 left, blue = class 2 right), one grasp across each box."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = (110 + rng.integers(0, 10, (size, size, 3))).astype(np.uint8)
        mask = np.zeros((size, size), np.uint8)
        grasps, classes = [], []
        for cls, cx, colour in ((1, 0.3 * size, (200, 40, 40)), (2, 0.7 * size, (40, 40, 200))):
            cy = size * (0.4 + 0.2 * rng.uniform())
            ang = rng.uniform(-math.pi / 2, math.pi / 2)
            box = np.round(GraspRect(cx, cy, ang, 0.3 * size, 0.16 * size).corners()).astype(np.int32)
            cv2.fillPoly(img, [box], colour)
            cv2.fillPoly(mask, [box], cls)
            grasps.append(GraspRect(cx, cy, ang + math.pi / 2, 0.26 * size, 0.12 * size))
            classes.append(cls)
        out.append(Sample(image=img, mask=mask, grasps=grasps, grasp_classes=classes, key=f"scene{i}"))
    return out


@pytest.fixture(scope="module")
def overfit(tmp_path_factory) -> dict:
    """A tiny VGG16 trained to overfit four two-object scenes (shared by tests needing a trained model)."""
    torch.manual_seed(0)
    scenes = _scenes()
    train_set = ListDataset(scenes * 4, CLASSES)  # 4 steps of batch 4 per epoch
    out_dir = tmp_path_factory.mktemp("overfit")
    # A decoder of 16 channels at this width: with 4 a class can lose all its live units and never appear.
    cfg = {"backbone": "vgg16", "width": 0.125, "variant": "both_c3", "fusion_channels": [128, 128, 128, 128]}
    res = train(
        TrainConfig(model=cfg, epochs=30, lr=3e-3, batch_size=4, seed=0, input_size=64, augment=False),
        train_set,
        None,
        out_dir,
        progress=False,
        command="pytest overfit",
    )
    return {"result": res, "scenes": ListDataset(scenes, CLASSES), "out_dir": out_dir}


def test_tiny_model_overfits_tiny_set(overfit) -> None:
    """Training on four scenes drops the loss by > 10x and gets nearly every (image, class) grasp right."""
    hist = overfit["result"]["history"]
    first, last = hist[0]["train_loss"]["total"], hist[-1]["train_loss"]["total"]
    assert last < first / 10
    det = GraspDetector.from_checkpoint(overfit["result"]["last_path"])
    metrics = evaluate(det, overfit["scenes"])
    assert metrics["n_pairs"] == 8  # per (image, ground-truth class), two objects per image
    assert metrics["accuracy"] >= 0.75
    assert metrics["miou"] > 0.8


def test_detect_target_runs_one_class(overfit) -> None:
    """detect(rgb, target=name) returns only that object, with its grasp centred on its predicted mask."""
    det = GraspDetector.from_checkpoint(overfit["result"]["last_path"])
    scene = overfit["scenes"][0]
    both = det.detect(scene.image)
    assert sorted(d.class_name for d in both) == ["blue", "red"]
    only = det.detect(scene.image, target="blue")
    assert len(only) == 1 and isinstance(only[0], Detection) and only[0].class_name == "blue"
    g = only[0].grasp
    assert only[0].mask[int(g.y), int(g.x)]


def test_run_directory_records_config_and_command(overfit) -> None:
    """The run directory holds run.json with the resolved config and command, and both checkpoints."""
    import json

    info = json.loads((overfit["out_dir"] / "run.json").read_text())
    assert info["command"] == "pytest overfit"
    assert info["model_config"]["backbone"] == "vgg16" and info["model_config"]["attention"] is True
    assert info["epochs"] == 30 and info["batch_size"] == 4 and info["split_negatives"] is False
    assert info["versions"]["torch"].startswith(torch.__version__.split("+")[0]) and "cell" in info["versions"]
    assert (overfit["out_dir"] / "best.pt").is_file() and (overfit["out_dir"] / "last.pt").is_file()


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    """A saved checkpoint is plain data (weights_only) and rebuilds a model with identical outputs."""
    torch.manual_seed(0)
    model = build_model({"n_classes": 3, **TINY_CFG}).eval()
    path = save_checkpoint(
        tmp_path / "m.pt",
        model=model,
        class_names=CLASSES,
        metrics={"accuracy": 0.5},
        command="cell train --epochs 1",
        seed=7,
        epoch=3,
    )
    raw = torch.load(path, weights_only=True)
    assert set(raw) >= {"state_dict", "model_config", "class_names", "metrics", "command", "seed", "epoch"}
    assert raw["seed"] == 7 and raw["epoch"] == 3 and raw["command"] == "cell train --epochs 1"
    again, ckpt = model_from_checkpoint(path)
    x = torch.rand(1, 3, 67, 93)
    with torch.no_grad():
        a, b = model(x, torch.tensor([1])), again(x, torch.tensor([1]))
    for key in ("seg_logits", "grasp_offsets", "angle_logits", "score_logits"):
        assert torch.equal(a[key], b[key])
    assert ckpt["class_names"] == CLASSES and ckpt["metrics"]["accuracy"] == 0.5
    assert not list(tmp_path.glob(".*tmp"))  # the temporary file was renamed away
    # Readable as a plainly written file is (0666 less the umask), not owner-only like the temporary file; a
    # rewritten one (a stored threshold) keeps the permissions it has.
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    fresh = save_checkpoint(tmp_path / "fresh.pt", model=model, class_names=CLASSES)
    assert fresh.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777
    fresh.chmod(0o640)
    store_detection(fresh, {"presence_threshold": 0.5})
    assert fresh.stat().st_mode & 0o777 == 0o640
    assert load_checkpoint(fresh)["detection"]["presence_threshold"] == 0.5


def test_checkpoint_mismatch_and_corruption(tmp_path: Path) -> None:
    """Another class list or architecture, a damaged file and a missing file all raise PerceptionError."""
    model = build_model({"n_classes": 3, **TINY_CFG})
    path = save_checkpoint(tmp_path / "m.pt", model=model, class_names=CLASSES)
    with pytest.raises(PerceptionError, match=r"trained for classes.*only in checkpoint \['red', 'blue'\]"):
        GraspDetector.from_checkpoint(path, expected_class_names=["background", "cup", "mouse"])
    with pytest.raises(PerceptionError, match="another architecture: backbone"):
        load_checkpoint(path, expected_config={"n_classes": 3, **TINY_CFG, "backbone": "vgg16"})
    with pytest.raises(PerceptionError, match="grasp_level"):
        load_checkpoint(
            path,
            expected_config={"n_classes": 3, "backbone": "mobilenet_v2", "width": 0.25, "variant": "both_c4"},
        )
    with pytest.raises(PerceptionError, match="corrupt"):
        GraspDetector.from_checkpoint(write_garbage(tmp_path / "bad.pt"))
    truncated = tmp_path / "cut.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(PerceptionError, match="corrupt"):
        GraspDetector.from_checkpoint(truncated)
    with pytest.raises(PerceptionError, match="no checkpoint at"):
        GraspDetector.from_checkpoint(tmp_path / "absent.pt")
    tampered = torch.load(path, weights_only=True)
    tampered["model_config"]["backbone"] = "resnet18"
    torch.save(tampered, tmp_path / "tampered.pt")
    with pytest.raises(PerceptionError, match="does not fit this architecture"):
        GraspDetector.from_checkpoint(tmp_path / "tampered.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "foreign.pt")
    with pytest.raises(PerceptionError, match="not written by save_checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(PerceptionError, match="save_checkpoint: 2 class names given for a model with n_classes=3"):
        save_checkpoint(tmp_path / "x.pt", model=model, class_names=CLASSES[:2])


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path: Path, monkeypatch) -> None:
    """A NaN loss in epoch 2 raises PerceptionError; last.pt still holds the finite weights of epoch 1."""
    data = ListDataset(_scenes(2), CLASSES)
    calls = {"n": 0}
    real = train_mod.compute_loss

    def flaky(outputs, batch, **options):
        calls["n"] += 1
        loss, parts = real(outputs, batch, **options)
        if calls["n"] > 2:  # epoch 1 = 2 steps of batch 1
            loss = loss * float("nan")
        return loss, parts

    monkeypatch.setattr(train_mod, "compute_loss", flaky)
    with pytest.raises(PerceptionError, match=r"loss became nan at epoch 2.*last good checkpoint"):
        train(
            TrainConfig(model=TINY_CFG, epochs=3, lr=1e-3, batch_size=1, input_size=64, augment=False),
            data,
            None,
            tmp_path,
            progress=False,
        )
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())


def test_resume_continues_from_last_checkpoint(tmp_path: Path) -> None:
    """resume=True continues after the epochs in last.pt; a different architecture refuses to resume."""
    data = ListDataset(_scenes(2), CLASSES)
    kw = {"lr": 1e-3, "batch_size": 2, "input_size": 64, "augment": True, "seed": 3}
    train(TrainConfig(model=TINY_CFG, epochs=1, **kw), data, data, tmp_path, progress=False)
    res = train(TrainConfig(model=TINY_CFG, epochs=2, **kw), data, data, tmp_path, resume=True, progress=False)
    assert res["epochs_run"] == 1
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["epoch"] == 2 and [h["epoch"] for h in ckpt["metrics"]["history"]] == [1, 2]
    assert "optimizer" in ckpt and "val" in ckpt["metrics"]["history"][-1]
    assert not list(tmp_path.glob("epoch*.pt"))  # only with keep_epochs
    with pytest.raises(PerceptionError, match="another architecture"):
        other = TrainConfig(model={**TINY_CFG, "variant": "fusion_c3"}, epochs=3, **kw)
        train(other, data, data, tmp_path, resume=True, progress=False)


def test_a_validation_split_without_any_class_object_is_refused(tmp_path: Path) -> None:
    """Validation images whose masks hold no class object give no accuracy to judge an epoch by: one line, and no
    best.pt claimed."""
    data = ListDataset(_scenes(2), CLASSES)
    empty = ListDataset([Sample(image=s.image, mask=np.zeros_like(s.mask), key=f"empty{i}")
                         for i, s in enumerate(_scenes(2))], CLASSES)
    cfg = TrainConfig(model=TINY_CFG, epochs=1, lr=1e-3, batch_size=2, input_size=64, augment=False)
    with pytest.raises(PerceptionError, match=r"validation images \(2\) hold no class object with a grasp"):
        train(cfg, data, empty, tmp_path, progress=False)
    assert not (tmp_path / "best.pt").exists()


def test_keep_epochs_writes_each_epochs_weights(tmp_path: Path) -> None:
    """keep_epochs writes epoch<N>.pt every epoch: that epoch's weights (the last one's equal last.pt's), without
    the optimiser state, loadable as a detector."""
    data = ListDataset(_scenes(2), CLASSES)
    cfg = TrainConfig(model=TINY_CFG, epochs=2, lr=1e-2, batch_size=2, input_size=64, augment=False, keep_epochs=True)
    train(cfg, data, data, tmp_path, progress=False)
    first, second, last = (load_checkpoint(tmp_path / n) for n in ("epoch1.pt", "epoch2.pt", "last.pt"))
    assert (first["epoch"], second["epoch"]) == (1, 2) and "optimizer" not in first and "optimizer" in last
    assert all(torch.equal(v, last["state_dict"][k]) for k, v in second["state_dict"].items())
    assert any(not torch.equal(v, second["state_dict"][k]) for k, v in first["state_dict"].items())
    assert GraspDetector.from_checkpoint(tmp_path / "epoch1.pt").class_names == list(CLASSES)


def test_best_by_recall_at_threshold_picks_the_epoch_finding_most_objects(tmp_path: Path, monkeypatch) -> None:
    """best_by recall_at_threshold makes best.pt the epoch whose recall at the threshold chosen on the validation
    split is highest, whatever its image accuracy; validation without a class to miss falls back to accuracy; an
    unknown best_by is one line."""
    from cell.core.validate import from_data
    from perception.calibrate import ScoreCalibration

    data = ListDataset(_scenes(2), CLASSES)
    recalls = [0.4, 0.9, 0.6]  # epochs 1-3; then best.pt's own threshold at the end

    def chosen(collected, *a, **k):  # stands in for the threshold choice, epoch by epoch
        recall = recalls.pop(0) if recalls else 0.9
        return ScoreCalibration(presence_threshold=0.5, max_false_per_100_images=1.0, images=2,
                                false_per_100_images=0.0, false_per_100_images_before=0.0, worst_class=None,
                                worst_class_per_100_images=0.0, recall=recall, recall_before=1.0)

    import perception.calibrate as calibrate

    monkeypatch.setattr(calibrate, "choose_threshold", chosen)
    kw = {"model": TINY_CFG, "epochs": 3, "lr": 1e-2, "batch_size": 2, "input_size": 64, "augment": False}
    train(TrainConfig(**kw, best_by="recall_at_threshold", keep_epochs=True), data, data, tmp_path / "r",
          progress=False)
    best = load_checkpoint(tmp_path / "r" / "best.pt")
    assert best["epoch"] == 2 and best["metrics"]["best"] == 0.9
    assert [h["val"]["image_accuracy"] for h in best["metrics"]["history"]]  # the table is still recorded
    monkeypatch.undo()
    # The tiny scenes hold every class in every image: nothing to count false detections against.
    res = train(TrainConfig(**kw, best_by="recall_at_threshold"), data, data, tmp_path / "f", progress=False)
    history = load_checkpoint(tmp_path / "f" / "last.pt")["metrics"]["history"]
    assert res["best"] == max(h["val"]["image_accuracy"] for h in history)
    assert all("recall_at_threshold" not in h["val"] for h in history)
    with pytest.raises(ConfigError, match=r"best_by: must be one of image_accuracy, recall_at_threshold"):
        from_data(TrainConfig, {"best_by": "loss"}, "cfg.yaml")


def test_a_resume_under_another_best_by_starts_the_best_afresh(tmp_path: Path) -> None:
    """The best metric recorded under one best_by does not hold back best.pt under another after a resume."""
    from perception.checkpoint import _write

    data = ListDataset(_scenes(2), CLASSES)
    kw = {"model": TINY_CFG, "lr": 1e-3, "batch_size": 2, "input_size": 64, "augment": False}
    train(TrainConfig(**kw, epochs=1), data, data, tmp_path, progress=False)
    last = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=False)
    last["metrics"]["best"] = 10.0  # unbeatable by any accuracy or recall
    _write(tmp_path / "last.pt", last)
    train(TrainConfig(**kw, epochs=2), data, data, tmp_path, resume=True, progress=False)
    assert load_checkpoint(tmp_path / "best.pt")["epoch"] == 1  # same best_by: the record stands
    train(TrainConfig(**kw, epochs=3, best_by="recall_at_threshold"), data, data, tmp_path, resume=True,
          progress=False)
    assert load_checkpoint(tmp_path / "best.pt")["epoch"] == 3


def test_lr_decay_is_time_based_per_epoch() -> None:
    """The lr after e epochs is lr0 / (1 + decay * e): 1e-4 decays by 8e-5 per epoch as the paper's recipe."""
    assert lr_factor(0, 8e-5) == 1.0
    assert lr_factor(100, 8e-5) == pytest.approx(1 / 1.008)
    assert lr_factor(2, 0.5) == pytest.approx(0.5)


def test_training_targets_follow_the_target_class() -> None:
    """Each training view attends to one class (teacher-forced GT mask) and encodes only that class's grasps."""
    data = ListDataset(_scenes(1), CLASSES)
    ds = GraspTrainingSet(data, input_size=64, model_config={"n_classes": 3, **TINY_CFG}, augment=False)
    item = ds[0]
    c = int(item["target_class"])
    assert c in (1, 2)
    mask = item["mask"].numpy()
    assert np.array_equal(item["attention_mask"].numpy() > 0, mask == c)
    assert int(item["score"].sum()) >= 1
    g = next(g for g, k in zip(data[0].grasps, data[0].grasp_classes, strict=True) if k == c)
    assert item["score"][int(g.y // 8), int(g.x // 8)] == 1
    other = next(g for g, k in zip(data[0].grasps, data[0].grasp_classes, strict=True) if k != c)
    assert item["score"][int(other.y // 8), int(other.x // 8)] == 0
    plain = GraspTrainingSet(
        data, input_size=64, model_config={"n_classes": 3, **TINY_CFG, "variant": "fusion_c3"}, augment=False
    )[0]
    assert (
        plain["attention_mask"].min() == 1 and int(plain["score"][int(other.y // 8), int(other.x // 8)]) == 1
    )


def test_cornell_train_checkpoint_detector_evaluate(tmp_path: Path) -> None:
    """A tiny Cornell folder trains, saves best.pt, loads into GraspDetector and evaluates with every metric."""
    root = write_cornell(tmp_path / "cornell", n_images=4, size=(96, 128), seed=1)
    data = CornellDataset(root)
    res = train(
        # the light model's backbone, tiny
        TrainConfig(model={"backbone": "resnet18", "width": 0.125}, epochs=2, lr=1e-3, batch_size=2, input_size=64),
        data,
        data,
        tmp_path / "run",
        progress=False,
        command="pytest e2e",
    )
    assert res["best_path"].is_file() and res["last_path"].is_file()
    det = GraspDetector.from_checkpoint(res["best_path"], device="cpu", expected_class_names=data.class_names)
    m = evaluate(det, data)
    assert set(m["accuracy_jaccard"]) == {"0.20", "0.25", "0.30", "0.35"}
    assert set(m["accuracy_angle"]) == {"10", "20", "30"}
    assert all(0.0 <= v <= 1.0 for v in [*m["accuracy_jaccard"].values(), *m["accuracy_angle"].values()])
    # A stricter Jaccard threshold can only lower accuracy; a looser angle threshold can only raise it.
    j = [m["accuracy_jaccard"][k] for k in ("0.20", "0.25", "0.30", "0.35")]
    a = [m["accuracy_angle"][k] for k in ("10", "20", "30")]
    assert j == sorted(j, reverse=True) and a == sorted(a)
    assert m["n_images"] == 4 and m["n_pairs"] == 4
    assert set(m["per_class_accuracy"]) <= {"cup", "mouse", "stapler"}
    assert 0.0 <= m["miou"] <= 1.0 and m["latency_ms_median"] > 0
    found = det.detect(data[0].image)
    assert all(d.class_name in data.class_names[1:] for d in found)


def test_object_wise_figure_tells_tints_from_family_seeds(tmp_path: Path) -> None:
    """A checkpoint records its spelling of object ids: in today's, a family instance of seed 3 (cup#3) is not
    the fixed cup in tint 3 (cup@tint3). One written before (no `object_id_spelling`) spelled tints name#<v>:
    its cup#3 counts as seen in a fixed-model dataset, old or new, and, ambiguous as written, for a family
    instance of seed 3 too."""
    torch.manual_seed(0)
    fixed = write_cornell(tmp_path / "fixed", n_images=2, size=(48, 64), per_folder=2)
    family = write_cornell(tmp_path / "family", n_images=2, size=(48, 64), per_folder=2)
    for root, info, ids in ((fixed, "variants: 0 1 2 3 4\n", ("cup#3", "mouse@tint1")),
                            (family, "objects: sampled\n", ("cup#3", "mouse#1"))):
        stems = sorted(p.name.removesuffix("r.png") for p in root.glob("*/*r.png"))
        (root / "objects.txt").write_text("".join(f"{st} {i}\n" for st, i in zip(stems, ids, strict=True)))
        (root / "synth.txt").write_text(info)
    names = CornellDataset(fixed).class_names
    model = build_model({"n_classes": len(names), **TINY_CFG}).eval()

    def seen(ckpt: Path, root: Path) -> tuple[int, int]:
        by = evaluate(GraspDetector.from_checkpoint(ckpt), CornellDataset(root))["by_instance"]
        return by["seen"]["images"], by["unseen"]["images"]

    today = save_checkpoint(tmp_path / "today.pt", model=model, class_names=names,
                            training_objects=["cup#3", "mouse#1"])
    assert load_checkpoint(today)["object_id_spelling"] == OBJECT_ID_SPELLING
    assert seen(today, family) == (2, 0) and seen(today, fixed) == (0, 2)
    tints = save_checkpoint(tmp_path / "tints.pt", model=model, class_names=names,
                            training_objects=["cup@tint3", "mouse@tint1"])
    assert seen(tints, fixed) == (2, 0) and seen(tints, family) == (0, 2)
    old = load_checkpoint(today)
    del old["object_id_spelling"]
    torch.save(old, tmp_path / "old.pt")
    assert seen(tmp_path / "old.pt", fixed) == (2, 0) and seen(tmp_path / "old.pt", family) == (2, 0)


def test_rgbd_model_trains_on_cornell_depth_and_evaluates(tmp_path: Path) -> None:
    """model.input: rgbd trains on a Cornell folder's depth (pcdNNNNd.tiff, with NaN holes), its checkpoint says
    so, and evaluation hands each image's depth to the detector; data without depth is one clear error."""
    root = write_cornell(tmp_path / "cornell", n_images=4, size=(72, 96), seed=2, depth="tiff", depth_unit="m")
    for tiff in root.glob("*/pcd*d.tiff"):  # holes, as a real sensor leaves
        d = cv2.imread(str(tiff), cv2.IMREAD_UNCHANGED)
        d[:5, :7] = np.nan
        cv2.imwrite(str(tiff), d)
    data = CornellDataset(root, load_depth=True)
    views = GraspTrainingSet(data, input_size=48, model_config={"n_classes": 4, "input": "rgbd", **TINY_CFG})
    item = views[0]
    assert item["depth"].shape == (48, 48) and torch.isnan(item["depth"]).any()
    cfg = TrainConfig(model={**TINY_CFG, "input": "rgbd"}, epochs=1, lr=1e-3, batch_size=2, input_size=48)
    res = train(cfg, data, data, tmp_path / "run", progress=False)
    det = GraspDetector.from_checkpoint(res["best_path"])
    assert det.needs_depth and load_checkpoint(res["best_path"])["model_config"]["input"] == "rgbd"
    m = evaluate(det, data, measure_latency=False)
    assert m["n_pairs"] == 4 and 0.0 <= m["accuracy"] <= 1.0
    with pytest.raises(PerceptionError, match=r"has no depth") as e:
        evaluate(det, CornellDataset(root), measure_latency=False)
    assert "\n" not in str(e.value)
    with pytest.raises(PerceptionError, match=r"model.input: rgbd\) but sample '01/pcd0100r.png' has no depth"):
        train(cfg, CornellDataset(root), None, tmp_path / "nodepth", progress=False)


def test_rgb_checkpoint_starts_an_rgbd_model_with_depth_filters_at_zero(tmp_path: Path) -> None:
    """`cell train --init` of an RGB checkpoint into the same architecture with input: rgbd keeps the colour
    filters and starts the depth inputs at zero, so the RGB-D model's first output equals the RGB one's;
    any other architecture difference is still refused, naming the key."""
    root = write_cornell(tmp_path / "cornell", n_images=2, size=(72, 96), seed=4, depth="tiff", depth_unit="m")
    data = CornellDataset(root, load_depth=True)
    kw = {"epochs": 1, "lr": 1e-3, "batch_size": 2, "input_size": 48, "augment": False}
    rgb = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "rgb", progress=False)
    rgb_ckpt = load_checkpoint(rgb["best_path"])

    fresh = build_model({"n_classes": 4, **TINY_CFG, "input": "rgbd"}).state_dict()
    wide = train_mod.inflate_input_channels(rgb_ckpt["state_dict"], fresh)
    widened = [k for k in wide if wide[k].shape != rgb_ckpt["state_dict"][k].shape]
    assert len(widened) == 1 and wide[widened[0]].shape[1] == 5
    assert torch.equal(wide[widened[0]][:, :3], rgb_ckpt["state_dict"][widened[0]])
    assert not wide[widened[0]][:, 3:].any()

    a = model_from_checkpoint(rgb["best_path"])[0].eval()
    b = build_model({"n_classes": 4, **TINY_CFG, "input": "rgbd"})
    b.load_state_dict(wide)
    img = torch.rand(1, 3, 48, 48)
    depth = torch.rand(1, 48, 48) * 0.1 + 0.6
    with torch.no_grad():
        out_a, out_b = a(img), b.eval()(img, depth_m=depth)
    assert torch.allclose(out_a["seg_logits"], out_b["seg_logits"], atol=1e-4)

    # Through `cell train --init`: at a vanishing learning rate the run's colour filters stay the RGB ones.
    still = {**kw, "lr": 1e-12}
    rgbd = train(TrainConfig(model={**TINY_CFG, "input": "rgbd"}, **still), data, None, tmp_path / "rgbd",
                 init_checkpoint=rgb["best_path"], progress=False)
    first = load_checkpoint(rgbd["best_path"])["state_dict"][widened[0]]
    assert torch.allclose(first[:, :3], rgb_ckpt["state_dict"][widened[0]], atol=1e-6)
    assert float(first[:, 3:].abs().max()) < 1e-6

    with pytest.raises(PerceptionError, match="another architecture: attention: checkpoint True"):
        other = TrainConfig(model={**TINY_CFG, "variant": "fusion_c3", "input": "rgbd"}, **kw)
        train(other, data, None, tmp_path / "other", init_checkpoint=rgb["best_path"], progress=False)


def test_backbone_only_start_takes_the_backbone_of_another_variant_and_nothing_else(tmp_path: Path) -> None:
    """`init_part="backbone"` (the ablation's shared start) loads the backbone of a checkpoint of another
    Table I row and leaves the rest fresh; another backbone is refused, naming the key."""
    root = write_cornell(tmp_path / "cornell", n_images=2, size=(72, 96), seed=4)
    data = CornellDataset(root)
    kw = {"epochs": 1, "lr": 1e-3, "batch_size": 2, "input_size": 48, "augment": False}
    donor = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "donor", progress=False,
                  training_objects=["cup#1"])
    donor_state = load_checkpoint(donor["best_path"])["state_dict"]
    still = {**kw, "lr": 1e-12}  # the weights stay where they started
    row = TrainConfig(model={**TINY_CFG, "variant": "baseline_f3"}, **still)
    with pytest.raises(PerceptionError, match="another architecture"):
        train(row, data, None, tmp_path / "whole", init_checkpoint=donor["best_path"], progress=False)
    res = train(row, data, None, tmp_path / "row", init_checkpoint=donor["best_path"], init_part="backbone",
                progress=False, training_objects=["tape#2"])
    ck = load_checkpoint(res["best_path"])
    assert ck["model_config"]["attention"] is False and ck["training_objects"] == ["cup#1", "tape#2"]
    convs = [k for k, v in ck["state_dict"].items() if v.ndim == 4]
    backbone = [k for k in convs if k.startswith("backbone.")]
    assert backbone and all(torch.allclose(ck["state_dict"][k], donor_state[k], atol=1e-6) for k in backbone)
    # The fusion and heads are the row's own fresh ones, not the donor's (the same shapes where both have them).
    shared = [k for k in convs if not k.startswith("backbone.") and k in donor_state
              and donor_state[k].shape == ck["state_dict"][k].shape]
    assert shared and not any(torch.allclose(ck["state_dict"][k], donor_state[k], atol=1e-6) for k in shared)
    with pytest.raises(PerceptionError, match=r"another architecture: width: checkpoint 0\.25 vs expected 0\.5"):
        wider = TrainConfig(model={**TINY_CFG, "width": 0.5}, **still)
        train(wider, data, None, tmp_path / "wider", init_checkpoint=donor["best_path"], init_part="backbone",
              progress=False)


@pytest.mark.parametrize("part", ["backbone", "segmentation"])
def test_a_frozen_part_stays_as_loaded_while_the_rest_learns(tmp_path: Path, part: str) -> None:
    """``freeze``: the part's weights and batch-norm statistics end as they were loaded from another Table I
    row, also over a resumed epoch, while the other layers move. Refused in one line each: freezing a part
    left at random, freezing an RGB backbone's zero depth filters, resuming with another setting."""
    root = write_cornell(tmp_path / "cornell", n_images=2, size=(72, 96), seed=4, depth="tiff", depth_unit="m")
    data = CornellDataset(root, load_depth=True)
    kw = {"epochs": 1, "lr": 1e-3, "batch_size": 2, "input_size": 48, "augment": False}
    rgbd = {**TINY_CFG, "input": "rgbd"}
    donor = train(TrainConfig(model=rgbd, **kw), data, None, tmp_path / "donor", progress=False)
    before = load_checkpoint(donor["best_path"])["state_dict"]
    # Another seed than the donor's: the row's fresh layers start elsewhere than the donor's did.
    row = {"model": {**rgbd, "variant": "fusion_c3"}, "freeze": part, "seed": 3, **kw}
    train(TrainConfig(**{**row, "epochs": 2}), data, None, tmp_path / "frozen", init_checkpoint=donor["best_path"],
          init_part=part, progress=False)
    train(TrainConfig(**{**row, "epochs": 3}), data, None, tmp_path / "frozen", resume=True, progress=False)
    last = load_checkpoint(tmp_path / "frozen" / "last.pt")
    after = last["state_dict"]
    assert last["epoch"] == 3
    prefixes = ("backbone.",) if part == "backbone" else ("backbone.", "fuse.", "seg_head.")
    kept = [k for k in after if k.startswith(prefixes) and after[k].is_floating_point()]
    assert any("running_mean" in k for k in kept) and (part == "backbone" or any("seg_head" in k for k in kept))
    assert all(torch.equal(after[k], before[k]) for k in kept)
    rest = [k for k in after if not k.startswith(prefixes) and after[k].ndim == 4
            and k in before and before[k].shape == after[k].shape]
    assert rest and not any(torch.equal(after[k], before[k]) for k in rest)

    def refused(match: str, **how: Any) -> None:
        with pytest.raises(PerceptionError, match=match) as e:
            train(TrainConfig(**{**row, **how.pop("cfg", {})}), data, None, tmp_path / how.pop("out"),
                  progress=False, **how)
        assert "\n" not in str(e.value)

    refused("starts \\(some of\\) it at random", out="random")
    refused("another freeze setting", out="frozen", cfg={"freeze": "none", "epochs": 4}, resume=True)
    rgb = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "rgb", progress=False)
    refused("depth filters at zero", out="from-rgb", init_checkpoint=rgb["best_path"], init_part=part)
    if part == "segmentation":  # the fusion and seg head would stay at random with only the backbone loaded
        refused("at random", out="half", init_checkpoint=donor["best_path"], init_part="backbone")


def test_init_and_resume_keep_the_training_objects_of_the_runs_before(tmp_path: Path) -> None:
    """A checkpoint started from another (`--init`) records the object instances that one was trained on
    beside its own, and a resumed run keeps them: the object-wise figure counts an instance any of the
    runs saw as seen."""
    root = write_cornell(tmp_path / "cornell", n_images=2, size=(72, 96), seed=4)
    data = CornellDataset(root)
    kw = {"epochs": 1, "lr": 1e-3, "batch_size": 2, "input_size": 48, "augment": False}
    first = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "a", progress=False,
                  training_objects=["cup#1", "mouse#2"])
    assert load_checkpoint(first["best_path"])["training_objects"] == ["cup#1", "mouse#2"]
    second = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "b", progress=False,
                   init_checkpoint=first["best_path"], training_objects=["cup#1", "tape#3"])
    assert load_checkpoint(second["best_path"])["training_objects"] == ["cup#1", "mouse#2", "tape#3"]
    # Resumed for a second epoch with only its own data named: the earlier run's objects stay.
    more = {**kw, "epochs": 2}
    train(TrainConfig(model=TINY_CFG, **more), data, None, tmp_path / "b", progress=False, resume=True,
          training_objects=["tape#3"])
    last = load_checkpoint(tmp_path / "b" / "last.pt")
    assert last["epoch"] == 2 and last["training_objects"] == ["cup#1", "mouse#2", "tape#3"]
    # Data that does not name its objects: the weights have seen instances nobody recorded, so nothing is
    # recorded (and `cell eval` gives no object-wise figure) rather than the earlier list alone.
    unnamed = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "c", progress=False,
                    init_checkpoint=first["best_path"])
    assert load_checkpoint(unnamed["best_path"])["training_objects"] == []
    # Started from a checkpoint that spelled tints name#<v>: its cup#1 may have been the tint, so it is both.
    old = load_checkpoint(first["best_path"])
    del old["object_id_spelling"]
    torch.save(old, tmp_path / "old.pt")
    after = train(TrainConfig(model=TINY_CFG, **kw), data, None, tmp_path / "d", progress=False,
                  init_checkpoint=tmp_path / "old.pt", training_objects=["tape@tint3"])
    assert load_checkpoint(after["best_path"])["training_objects"] == [
        "cup#1", "cup@tint1", "mouse#2", "mouse@tint2", "tape@tint3"]
