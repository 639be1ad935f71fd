"""`cell check`: the preflight."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from cell.core.errors import ConfigError

if TYPE_CHECKING:
    from cell.config import CellConfig

HELP = "preflight: load the config, robot model, drivers, calibration and checkpoint; one line each"
EXAMPLE = "cell check --sim\ncell check --config my-cell.yaml --set robot.speed_scale=0.3"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cell.args import add_config_args

    add_config_args(p)
    p.add_argument("--no-connect", action="store_true", help="build the drivers but do not connect to them")


def main(args: argparse.Namespace) -> int:
    from cell.args import config_from_args
    from cell.preflight import report_config_error

    try:
        cfg = config_from_args(args)
    except ConfigError as e:  # the preflight's first line, in its format, rather than the CLI's error line
        return report_config_error(e)
    return run(cfg, connect=not args.no_connect)


def run(cfg: CellConfig, *, connect: bool = True) -> int:
    """Check every component of the cell `cfg`, one line each; 0 when all are ok."""
    from cell.preflight import run_preflight

    return run_preflight(cfg, connect=connect)
