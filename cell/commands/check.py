"""`cell check`: the preflight."""

from __future__ import annotations

import argparse

HELP = "preflight: load the config, robot model, drivers, calibration and checkpoint; one line each"
EXAMPLE = "cell check --sim\ncell check --config my-cell.yaml --set robot.speed_scale=0.3"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cell.args import add_config_args

    add_config_args(p)
    p.add_argument("--no-connect", action="store_true", help="build the drivers but do not connect to them")


def run(args: argparse.Namespace) -> int:
    from cell.preflight import run_preflight

    return run_preflight(args)
