"""Which torch device a run uses: one rule for training, evaluation and the ablation."""

from __future__ import annotations

from cell.core.errors import ConfigError

__all__ = ["resolve_device"]


def resolve_device(name: str) -> str:
    """The device named by `name`: "auto" is "cuda" where CUDA is available, else "cpu"; "cpu", "cuda"
    and "cuda:N" stand as given.

    Raises `ConfigError` for another name, or for a CUDA device on a machine without CUDA.
    """
    import torch  # here: the commands import this module before they know they will run a model

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if not (name == "cpu" or name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit())):
        raise ConfigError(f"--device {name!r}: expected cpu, cuda, cuda:N or auto")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    return name
