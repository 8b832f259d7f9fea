"""`mgspa envs`: NOT IMPLEMENTED YET (placeholder so the CLI parser builds while work is in progress)."""

from __future__ import annotations


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(name, help="(not implemented yet)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    raise NotImplementedError("mgspa envs is not implemented yet")
