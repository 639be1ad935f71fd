"""Build drivers from config by type name.

Each implementation registers a small config dataclass and a factory under `(kind, type_name)`;
`cell.config` validates a device section against the registered dataclass, and `build` constructs the
driver. No if/elif chains over device types anywhere.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cell.core.errors import ConfigError

__all__ = ["KINDS", "DriverSpec", "build", "get", "register", "types_of"]

KINDS = ("camera", "arm", "gripper")


@dataclass(frozen=True)
class DriverSpec:
    kind: str
    type_name: str
    config_cls: type
    factory: Callable[..., Any]  # factory(config, context) -> Device


_REGISTRY: dict[tuple[str, str], DriverSpec] = {}


def register(kind: str, type_name: str, config_cls: type) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: register `factory(config, context)` building a `kind` driver named `type_name`."""
    if kind not in KINDS:
        raise ValueError(f"unknown device kind {kind!r}; one of {KINDS}")

    def deco(factory: Callable[..., Any]) -> Callable[..., Any]:
        _REGISTRY[(kind, type_name)] = DriverSpec(kind, type_name, config_cls, factory)
        return factory

    return deco


def _load_builtin() -> None:
    # Importing the implementation modules registers them; SDKs inside are imported lazily.
    import drivers.implementations  # noqa: F401


def types_of(kind: str) -> list[str]:
    _load_builtin()
    return sorted(t for (k, t) in _REGISTRY if k == kind)


def get(kind: str, type_name: str) -> DriverSpec:
    _load_builtin()
    try:
        return _REGISTRY[(kind, type_name)]
    except KeyError:
        raise ConfigError(
            f"unknown {kind} type {type_name!r}; registered types: {', '.join(types_of(kind)) or 'none'}"
        ) from None


def build(kind: str, type_name: str, config: Any, context: Any = None) -> Any:
    """Construct (not connect) the driver registered under `(kind, type_name)`."""
    return get(kind, type_name).factory(config, context)
