"""The ``mgspa`` command line: thin argument parsing over the package's layers.

Each subcommand lives in its own module of this package, exposing ``register(subparsers)`` (adds its
parser and sets ``func``) and nothing else that the CLI needs. Imports are deferred to the subcommand
that runs so that ``mgspa envs`` does not pay for importing the training stack.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["main", "SUBCOMMANDS", "CLIError", "HelpFormatter"]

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


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every flag's help ends with its default, once: not for switches (``store_true``), for flags
    without a default (``None``), nor where the help already says what the default is."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("%(default)" in text or "default" in text.lower() or action.default in (None, argparse.SUPPRESS)
                or isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
                or not action.option_strings and action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE)):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("torchrl_mgspa")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mgspa", description="Robust MARL under state uncertainty (MG-SPA).")
    parser.add_argument("--version", action="version", version=f"mgspa (torchrl_mgspa) {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in SUBCOMMANDS.items():
        mod = importlib.import_module(f"torchrl_mgspa.cli.{module}")
        mod.register(sub, name)
    for p in sub.choices.values():  # one help convention for every subcommand: each flag shows its default once
        p.formatter_class = HelpFormatter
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
        sys.stdout.flush()
    except (CLIError, ValueError) as err:
        # ValueError is what the Python API raises for bad input; the CLI shows the same message.
        print(f"mgspa: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`mgspa inspect RUN | head`): stop quietly. Point stdout at devnull so
        # that the interpreter's final flush does not raise again.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
