"""The ``pijepa`` console script.

Each subpackage that offers long jobs exposes ``register(subparsers)`` in its
own ``cli`` module; this file only gathers them, so subcommands live beside
the code they drive.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

import pijepa_trl

#: Modules providing ``register(subparsers)``, in the order ``--help`` lists them.
COMMAND_MODULES = (
    "pijepa_trl.navworld.cli",
    "pijepa_trl.data.cli",
    "pijepa_trl.encoders.cli",
    "pijepa_trl.world_model.cli",
    "pijepa_trl.policy.cli",
    "pijepa_trl.evaluation.cli",
)


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog="pijepa",
        description="Policy-guided world-model planning for language-conditioned navigation.",
    )
    parser.add_argument(
        "--version", action="version", version=f"pijepa_trl {pijepa_trl.__version__}"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if _available(name):
            importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pijepa``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        return int(handler(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"pijepa {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
