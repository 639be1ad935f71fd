"""The training config section and the device rule."""

from __future__ import annotations

from pathlib import Path

import pytest

from cell.core.errors import ConfigError, PerceptionError
from cell.core.validate import from_data
from perception.config import TrainConfig
from perception.device import resolve_device

CONFIGS = Path(__file__).resolve().parents[2] / "cell" / "configs"


def test_train_config_validates_on_construction() -> None:
    """A TrainConfig built in code is checked like one from YAML: bounds and the model section."""
    with pytest.raises(ConfigError, match=r"^epochs: expected a value >= 1 and <= 10000, found 0$"):
        TrainConfig(epochs=0)
    with pytest.raises(ConfigError, match=r"^lr: expected a value > 0.0"):
        TrainConfig(lr=0.0)
    with pytest.raises(ConfigError, match=r"^model: unknown backbone 'vgg17'"):
        TrainConfig(model={"backbone": "vgg17"})
    with pytest.raises(ConfigError, match=r"^model: unknown model variant 'both_c5'"):
        TrainConfig(model={"variant": "both_c5"})
    assert TrainConfig(batch_size=8).batch_size == 8


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("train-*.yaml")), ids=lambda p: p.name)
def test_shipped_training_configs_load(path: Path) -> None:
    """Every shipped training config loads into TrainConfig through from_data."""
    import yaml

    cfg = from_data(TrainConfig, yaml.safe_load(path.read_text()), str(path))
    assert isinstance(cfg, TrainConfig) and cfg.epochs >= 1 and "backbone" in cfg.model


def test_bad_training_config_names_file_and_key(tmp_path: Path) -> None:
    """A misspelt key or a bad value in a training config file names the file and the key."""
    with pytest.raises(ConfigError, match=r"train.yaml: epoch: unknown key \(did you mean 'epochs'\?\)"):
        from_data(TrainConfig, {"epoch": 3}, str(tmp_path / "train.yaml"))
    with pytest.raises(ConfigError, match=r"train.yaml: batch_size: expected an integer, found 'eight'"):
        from_data(TrainConfig, {"batch_size": "eight"}, str(tmp_path / "train.yaml"))


def test_train_takes_a_train_config(tmp_path: Path) -> None:
    """train() called the old way, with a model dict, says to build a TrainConfig."""
    from perception.train import train

    with pytest.raises(PerceptionError, match=r"takes a perception\.config\.TrainConfig, got dict"):
        train({"backbone": "resnet18"}, [], None, tmp_path)


def test_resolve_device() -> None:
    """cpu passes, auto picks an available device, unknown names and absent CUDA are config errors."""
    import torch

    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cuda:x", "cudafoo"):
        with pytest.raises(ConfigError, match="expected cpu, cuda, cuda:N or auto"):
            resolve_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda:0")
