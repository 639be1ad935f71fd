"""The `cell` command line: the entry point only.

Each command module (`cell.commands.<name>`) has HELP, EXAMPLE, `add_arguments(p)`, `main(args)` (turns the
parsed arguments into configs and options) and `run(cfg, ...)` (the work). This module parses, sets up
logging and dispatches; user mistakes (any `CellError`) become one line on stderr and a non-zero exit (2 for
configuration errors), never a traceback. Nothing imports this module but the `cell` script and tests.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from cell.core.errors import CellError, ConfigError

__all__ = ["main"]

log = logging.getLogger("cell")

COMMANDS = ("run", "check", "calibrate", "dataset", "train", "verifier", "eval", "ablation", "report", "review")


def _parser() -> argparse.ArgumentParser:
    modules = [importlib.import_module(f"cell.commands.{name}") for name in COMMANDS]
    parser = argparse.ArgumentParser(
        prog="cell",
        description="Grasp named objects with an AUBO i5 cell, or rehearse it all in simulation.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n  " + "\n  ".join(line for m in modules for line in m.EXAMPLE.splitlines()),
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, m in zip(COMMANDS, modules, strict=True):
        p = sub.add_parser(
            name, help=m.HELP, description=m.HELP, epilog="example:\n  " + m.EXAMPLE.replace("\n", "\n  "),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        m.add_arguments(p)
        p.set_defaults(func=m.main)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
        args.argv = argv
    except SystemExit as e:  # argparse already printed its one-line usage error or the help
        return int(e.code or 0)
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    for noisy in ("transitions", "OpenGL"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, logging.getLogger().level))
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
