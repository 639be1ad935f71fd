"""The `cell` command line.

Each command is a function taking parsed arguments; user mistakes (any `CellError`) become one line on
stderr and a non-zero exit (2 for configuration errors), never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from cell.errors import CellError, ConfigError

__all__ = ["main"]

log = logging.getLogger("cell")

EXAMPLES = {
    "check": "cell check --sim\n  cell check --config my-cell.yaml --set robot.speed_scale=0.3",
}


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
    from cell.config import load_config, shipped_config_path

    if args.config:
        return load_config(args.config, args.overrides)
    if args.sim:
        return load_config(shipped_config_path("sim.yaml"), args.overrides)
    raise ConfigError("no cell config given: pass --sim for the simulated cell or --config FILE for a real one")


def _cmd_check(args: argparse.Namespace) -> int:
    from cell.preflight import run_preflight

    return run_preflight(args)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cell",
        description="Grasp named objects with an AUBO i5 cell, or rehearse it all in simulation.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  " + "\n  ".join(EXAMPLES.values()),
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands: list[tuple[str, str, Callable[[argparse.ArgumentParser], None], Callable]] = [
        ("check", "preflight: load the config, robot model, drivers, calibration and checkpoint",
         _check_args, _cmd_check),
    ]
    for name, help_text, add_args, fn in commands:
        p = sub.add_parser(
            name, help=help_text, description=help_text, epilog="example:\n  " + EXAMPLES[name],
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        add_args(p)
        p.set_defaults(func=fn)
    return parser


def _check_args(p: argparse.ArgumentParser) -> None:
    add_config_args(p)
    p.add_argument("--no-connect", action="store_true", help="build the drivers but do not connect to them")


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse already printed its one-line usage error or the help
        return int(e.code or 0)
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"cell: config error: {e}", file=sys.stderr)
        return 2
    except CellError as e:
        print(f"cell: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("cell: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":
    sys.exit(main())
