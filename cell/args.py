"""Argument-parsing helpers shared by the commands (the CLI entry point only dispatches to them)."""

from __future__ import annotations

import argparse
import shlex

from cell.core.errors import ConfigError

__all__ = ["add_config_args", "command_line", "config_from_args"]


def add_config_args(p: argparse.ArgumentParser) -> None:
    """--sim | --config FILE, plus repeated --set key.path=value."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sim", action="store_true", help="use the shipped simulated cell (sim.yaml)")
    g.add_argument("--config", metavar="FILE", help="a cell config YAML file (see cell/configs/aubo-real.yaml)")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override one config value, e.g. --set robot.speed_scale=0.3 (repeatable)",
    )


def config_from_args(args: argparse.Namespace):
    """The `CellConfig` named by --sim / --config with the --set overrides applied."""
    from cell.config import load_config, shipped_config_path

    if args.config:
        return load_config(args.config, args.overrides)
    if args.sim:
        return load_config(shipped_config_path("sim.yaml"), args.overrides)
    raise ConfigError("no cell config given: pass --sim for the simulated cell or --config FILE for a real one")


def command_line(args: argparse.Namespace | list[str]) -> str:
    """The command as typed, for recording in checkpoints, calibrations and run folders."""
    argv = args if isinstance(args, list) else getattr(args, "argv", [])
    return "cell " + shlex.join(argv)
