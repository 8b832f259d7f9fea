"""``mgspa envs``: list the scenarios with their groups and the observation/action sizes of each.

The sizes are read from the specs of the environments ``make_env`` builds, not from a table.
"""

from __future__ import annotations

import argparse
import json

__all__ = ["register"]

_BACKEND_CHOICES = ("mpe2", "vmas", "all")


def register(subparsers, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="list the scenarios, their agent groups and observation/action sizes",
        description="List every named scenario (or those given) with its mpe2 module, VMAS port, "
                    "groups, agents per group, observation and action sizes and action bounds, "
                    "as built by torchrl_mgspa.envs.make_env.",
    )
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="short names or mpe2 module names (default: every named scenario)")
    p.add_argument("--backend", choices=_BACKEND_CHOICES, default="all",
                   help="backend(s) to build the envs with (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of a table")
    p.set_defaults(func=_run)


def _bounds(low, high) -> str:
    """``[0,1]x5`` or ``[-1,1]x2 [0,1]x10``: run-length encoded per-dimension bounds."""
    runs: list[list] = []
    for lo, hi in zip(low, high):
        if runs and runs[-1][0] == (lo, hi):
            runs[-1][1] += 1
        else:
            runs.append([(lo, hi), 1])
    return " ".join(f"[{lo:g},{hi:g}]x{n}" for (lo, hi), n in runs)


def _collect(names: list[str], backends: list[str]) -> list[dict]:
    from torchrl_mgspa.envs import resolve_scenario
    from torchrl_mgspa.envs.info import scenario_info

    rows = []
    for name in names:
        spec = resolve_scenario(name)
        entry = {
            "name": spec.name,
            "description": spec.description,
            "mpe2_module": spec.mpe2_module_name,
            "based_on": spec.based_on_name,
            "mpe2_kwargs": dict(spec.mpe2_kwargs),
            "vmas_scenario": spec.vmas_scenario,
            "vmas_kwargs": dict(spec.vmas_kwargs),
            "backends": {},
        }
        for backend in backends:
            if backend == "vmas" and spec.vmas_scenario is None:
                entry["backends"][backend] = None
                continue
            info = scenario_info(spec.name, backend)
            entry["backends"][backend] = {"groups": {g: i.as_dict() for g, i in info.items()}}
        rows.append(entry)
    return rows


def _kwargs(kw: dict) -> str:
    return "(" + ", ".join(f"{k}={v!r}" for k, v in kw.items()) + ")" if kw else ""


def _print_table(rows: list[dict]) -> None:
    header = ("scenario", "backend", "module", "group", "n", "obs", "act", "action bounds")
    lines = [header]
    for r in rows:
        for backend, data in r["backends"].items():
            if r["based_on"]:  # a sized subclass: name what it extends, not the long import path
                base = r["based_on"] if backend == "mpe2" else r["based_on"].rsplit("_v", 1)[0]
                name = f"{base}[sized]"
            else:
                name = r["mpe2_module"] if backend == "mpe2" else str(r["vmas_scenario"])
            module = name + _kwargs(r["mpe2_kwargs"] if backend == "mpe2" else r["vmas_kwargs"])
            if data is None:
                lines.append((r["name"], backend, "(no VMAS port)", "-", "-", "-", "-", "-"))
                continue
            for group, g in data["groups"].items():
                lines.append((r["name"], backend, module, group, str(g["n_agents"]), str(g["obs_dim"]),
                              str(g["action_dim"]), _bounds(g["action_low"], g["action_high"])))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    for line in lines:
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip())


def _run(args: argparse.Namespace) -> int:
    from torchrl_mgspa.envs import list_scenarios

    backends = ["mpe2", "vmas"] if args.backend == "all" else [args.backend]
    if "vmas" in backends:
        try:
            import vmas  # noqa: F401
        except ImportError:
            if args.backend == "vmas":
                from torchrl_mgspa.cli import CLIError

                raise CLIError("the vmas backend needs the optional dependency vmas: "
                               "pip install torchrl_mgspa[vmas]")
            backends = ["mpe2"]  # --backend all on a machine without the extra: list what exists
    rows = _collect(args.scenarios or list_scenarios(), backends)
    if args.json:
        print(json.dumps({"backends": backends, "scenarios": rows}, indent=2))
    else:
        _print_table(rows)
    return 0
