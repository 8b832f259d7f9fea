"""The ``mgspa`` command line: thin argument parsing over the package's layers.

Each subcommand lives in its own module of this package, exposing ``register(subparsers)`` (adds its
parser and sets ``func``) and nothing else that the CLI needs. Imports are deferred to the subcommand
that runs so that ``mgspa envs`` does not pay for importing the training stack.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["main", "SUBCOMMANDS", "CLIError"]

#: subcommand name -> module under torchrl_mgspa.cli
SUBCOMMANDS = {
    "envs": "envs",
    "train": "train",
    "eval": "evaluate",
    "rmaq": "rmaq",
    "inspect": "inspect",
    "bench": "bench",
}


class CLIError(Exception):
    """A user error: printed as one line ``mgspa: error: ...`` with exit code 2, no traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mgspa", description="Robust MARL under state uncertainty (MG-SPA).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in SUBCOMMANDS.items():
        mod = importlib.import_module(f"torchrl_mgspa.cli.{module}")
        mod.register(sub, name)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args._argv = list(sys.argv[1:] if argv is None else argv)  # which flags were given (train --resume)
    try:
        if args.command != "train":  # train checks its ranges after TrainConfig's own checks
            from torchrl_mgspa.cli.limits import check

            check(args.command, args)
        rc = args.func(args)
    except (CLIError, ValueError) as err:
        # ValueError is what the Python API raises for bad input; the CLI shows the same message.
        print(f"mgspa: error: {err}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
