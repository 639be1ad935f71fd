"""Run folders: every run starts by writing its resolved config, command line and versions."""

from __future__ import annotations

import json
import shlex
import time
from pathlib import Path

import yaml

from cell.config import CellConfig
from cell.core.provenance import versions

__all__ = ["new_run_dir"]

def new_run_dir(cfg: CellConfig, kind: str, argv: list[str]) -> Path:
    """Create `<logs_dir>/<kind>-<UTC time>/` holding config.yaml, command.txt and versions.json."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    base = cfg.logs_dir
    run = base / f"{kind}-{stamp}"
    n = 1
    while run.exists():
        n += 1
        run = base / f"{kind}-{stamp}-{n}"
    run.mkdir(parents=True)
    data = cfg.to_data()
    data["source"] = str(cfg.source)
    data["overrides"] = list(cfg.overrides)
    (run / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    (run / "command.txt").write_text("cell " + shlex.join(argv) + "\n")
    (run / "versions.json").write_text(json.dumps(versions(), indent=2) + "\n")
    return run
