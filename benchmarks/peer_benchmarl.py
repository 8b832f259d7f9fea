"""Side-by-side throughput of our MADDPG and BenchMARL 1.5.2's MADDPG on CN (issue 6, W1/W2).

BenchMARL 1.5.2 pins torchrl 0.11, which cannot share an environment with torchrl_mgspa's
torchrl 0.14, so it runs in its own virtual environment, built on first use and cached
(default ``~/.cache/torchrl_mgspa/benchmarl-1.5.2-venv``). The venv gets the CPU build of
torch pinned first (an unpinned torch pulls a multi-GB CUDA build) and then exactly the
BenchMARL stack that was checked to install from this machine's indexes.

Each workload is run ``--repeats`` times, alternating peer and ours (peer, ours, peer,
ours, ...), each run in a fresh subprocess:

* peer: ``<venv>/bin/python benchmarks/_benchmarl_runner.py --workload W``
* ours: ``python benchmarks/throughput.py --workload W --algo maddpg --json`` in this
  interpreter (``--quick`` is passed on to both).

Both print one JSON line with at least ``frames``, ``wall_s``, ``frames_per_s`` and
``final_mean_episode_reward``. The summary gives, per workload, each side's frames/s
(min/median/max), the per-pair ratio ours/peer (median, min, max) and the final mean
episode rewards; everything, with the machine's description and load, goes to ``--out``.

Examples:
    python benchmarks/peer_benchmarl.py --quick --repeats 1 --peer-only
    python benchmarks/peer_benchmarl.py --workloads W1 W2 --repeats 3 --out results.json
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "ensure_venv", "summarize"]

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from throughput import _cpu_model  # noqa: E402  (our side's script; stdlib-only at import)
RUNNER = HERE / "_benchmarl_runner.py"
OURS = HERE / "throughput.py"
WORKLOADS = ("W1", "W2")
DEFAULT_VENV = Path.home() / ".cache" / "torchrl_mgspa" / "benchmarl-1.5.2-venv"
BENCHMARL_VERSION = "1.5.2"
# Checked to resolve from this machine's local indexes without any CUDA package:
# torchrl 0.11.1 needs torch>=2.1 and tensordict<0.12. BenchMARL declares torchvision;
# 0.28.0 is the release pinned to torch==2.13.0 (a newer one drags in a newer torch). It is
# PyPI's CUDA-built wheel, whose C ops do not register with the CPU torch ("operator
# torchvision::nms does not exist" on import) and no CPU build is on the indexes here;
# BenchMARL's MADDPG-on-VMAS path never imports torchvision, so it is left out of the check.
VENV_PINS = (
    "torch==2.13.0",
    "torchvision==0.28.0",
    "torchrl==0.11.1",
    "tensordict==0.11.0",
    "vmas==1.5.2",
    f"benchmarl=={BENCHMARL_VERSION}",
)
REQUIRED_KEYS = ("frames", "wall_s", "frames_per_s", "final_mean_episode_reward")
_CHECK_IMPORTS = (
    "import benchmarl, torch, torchrl, tensordict, vmas;"
    "from benchmarl.experiment import Experiment;"
    f"assert benchmarl.__version__ == {BENCHMARL_VERSION!r}, benchmarl.__version__;"
    "assert '+cpu' in torch.__version__ or not torch.version.cuda, torch.__version__"
)


class BenchError(RuntimeError):
    """A run or the venv build failed; the message says which and why."""


def _log(msg: str) -> None:
    print(f"[peer_benchmarl] {msg}", file=sys.stderr, flush=True)


def _venv_python(venv: Path) -> Path:
    return venv / "bin" / "python"


def _venv_works(venv: Path) -> bool:
    python = _venv_python(venv)
    if not python.exists():
        return False
    proc = subprocess.run(
        [str(python), "-c", _CHECK_IMPORTS], capture_output=True, text=True, timeout=300
    )
    if proc.returncode != 0:
        _log(f"venv {venv} is broken: {proc.stderr.strip().splitlines()[-1:]}")
    return proc.returncode == 0


def _pip(python: Path, *args: str) -> None:
    cmd = [str(python), "-m", "pip", "install", "--quiet", *args]
    _log("$ " + " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BenchError(f"pip failed ({proc.returncode}):\n{proc.stderr[-4000:]}")


def ensure_venv(venv: Path, *, rebuild: bool = False) -> dict[str, Any]:
    """Returns BenchMARL's venv, reusing it when its imports work and building it otherwise.

    Args:
        venv: directory of the virtual environment.
        rebuild: build it afresh even if it works.

    Returns:
        ``{"path", "built", "build_s"}``; ``build_s`` is None when the venv was reused.
    """
    venv = venv.expanduser().resolve()
    if not rebuild and _venv_works(venv):
        return {"path": str(venv), "built": False, "build_s": None}
    if venv.exists():
        # Only ever delete something that is a virtual environment (never a user's directory).
        if not (venv / "pyvenv.cfg").exists():
            raise BenchError(
                f"--venv {venv} exists and is not a virtual environment (no pyvenv.cfg); "
                "refusing to delete it: pass a new or a venv path"
            )
        _log(f"removing broken or stale venv {venv}")
        shutil.rmtree(venv)
    venv.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _log(f"building BenchMARL venv in {venv} (about a minute)")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = _venv_python(venv)
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
        f.write("\n".join(VENV_PINS) + "\n")
        constraints = f.name
    try:
        # torch first, on its own, so nothing later can resolve a CUDA build.
        _pip(python, "-c", constraints, "torch==2.13.0")
        _pip(python, "-c", constraints, f"benchmarl=={BENCHMARL_VERSION}", "vmas")
    finally:
        os.unlink(constraints)
    build_s = time.perf_counter() - t0
    if not _venv_works(venv):
        raise BenchError(f"venv {venv} was built but its imports fail (see above)")
    _log(f"venv built in {build_s:.0f} s")
    return {"path": str(venv), "built": True, "build_s": build_s}


def _run_json(cmd: list[str], *, env: dict[str, str], timeout: float, side: str) -> dict:
    t0 = time.perf_counter()
    load_before = os.getloadavg()
    _log(f"{side}: $ " + " ".join(cmd))
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, env=env, timeout=timeout, cwd=HERE.parent
        )
    except subprocess.TimeoutExpired as err:
        raise BenchError(f"{side} run exceeded --timeout-s {timeout:g}: {' '.join(cmd)}") from err
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise BenchError(
            f"{side} run failed (exit {proc.returncode}): {' '.join(cmd)}\n"
            f"{proc.stderr[-4000:]}"
        )
    # The last stdout line that parses as a JSON object is the result (libraries may print).
    for line in reversed(proc.stdout.strip().splitlines()):
        try:
            result = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(result, dict):
            break
    else:
        raise BenchError(f"{side} run printed no JSON line: {' '.join(cmd)}\n{proc.stdout[-2000:]}")
    missing = [k for k in REQUIRED_KEYS if k not in result]
    if missing:
        raise BenchError(f"{side} JSON lacks {missing} (needs {list(REQUIRED_KEYS)}): {line}")
    result["process_wall_s"] = elapsed
    result["loadavg_before"] = load_before
    result["loadavg_after"] = os.getloadavg()
    return result


def _stats(values: list[float]) -> dict[str, float] | None:
    values = [v for v in values if v is not None]
    if not values:
        return None
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def summarize(runs: list[dict]) -> dict[str, Any]:
    """Per-side frames/s stats, per-pair ratios ours/peer and final rewards for one workload.

    Args:
        runs: ``{"repeat", "side", "result"}`` records in run order; a pair is the peer and
            ours run of the same repeat.
    """
    by_side: dict[str, dict[int, dict]] = {"peer": {}, "ours": {}}
    for run in runs:
        by_side[run["side"]][run["repeat"]] = run["result"]
    out: dict[str, Any] = {}
    for side, results in by_side.items():
        if results:
            out[side] = {
                "frames": sorted({r["frames"] for r in results.values()}),
                "frames_per_s": _stats([r["frames_per_s"] for r in results.values()]),
                "final_mean_episode_reward": _stats(
                    [r["final_mean_episode_reward"] for r in results.values()]
                ),
            }
    pairs = sorted(set(by_side["peer"]) & set(by_side["ours"]))
    if pairs:
        ratios = [
            by_side["ours"][i]["frames_per_s"] / by_side["peer"][i]["frames_per_s"] for i in pairs
        ]
        out["ratio_ours_over_peer"] = {**_stats(ratios), "per_pair": ratios}
        if out["ours"]["frames"] != out["peer"]["frames"]:
            out["warning"] = (
                f"frames differ: ours {out['ours']['frames']} vs peer {out['peer']['frames']}; "
                "the ratio compares unequal work"
            )
    return out


def _our_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in ("torch", "torchrl", "tensordict", "vmas", "torchrl_mgspa"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    versions["python"] = platform.python_version()
    return versions


def _machine() -> dict[str, Any]:
    return {
        "nproc": os.cpu_count(),
        "nproc_available": len(os.sched_getaffinity(0)),
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "loadavg_at_start": os.getloadavg(),
    }


def _fmt(stats: dict | None, spec: str = ".0f") -> str:
    if stats is None:
        return "n/a"
    return f"{stats['median']:{spec}} [{stats['min']:{spec}}, {stats['max']:{spec}}]"


def _print_summary(summary: dict[str, dict]) -> None:
    print("median [min, max] over repeats")
    for workload, s in summary.items():
        print(f"{workload}:")
        for side in ("peer", "ours"):
            if side in s:
                label = "BenchMARL" if side == "peer" else "ours     "
                print(
                    f"  {label} frames/s {_fmt(s[side]['frames_per_s'])}  "
                    f"final mean episode reward {_fmt(s[side]['final_mean_episode_reward'], '.1f')}  "
                    f"(frames {s[side]['frames']})"
                )
        if "ratio_ours_over_peer" in s:
            print(f"  ratio ours/peer  {_fmt(s['ratio_ours_over_peer'], '.2f')} (per pair)")
        if "warning" in s:
            print(f"  WARNING: {s['warning']}")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=WORKLOADS)
    parser.add_argument("--repeats", type=int, default=3, help="A/B pairs per workload (>= 1)")
    parser.add_argument("--out", type=Path, default=Path("peer_benchmarl.json"))
    parser.add_argument("--share-params", action="store_true",
                        help="our side with one network per group, as BenchMARL's MADDPG shares its policy and critic")
    parser.add_argument("--other-actions", choices=("buffer", "policy"), default="buffer",
                        help="our MADDPG's actor loss: the other agents' actions from the sample (Lowe et al.) or "
                             "from their current policies, as BenchMARL's MADDPG does (TrainConfig.other_actions)")
    parser.add_argument("--quick", action="store_true", help="toy sizes: W1 12k, W2 3k frames")
    parser.add_argument("--peer-only", action="store_true", help="run only the BenchMARL side")
    parser.add_argument("--venv", type=Path, default=DEFAULT_VENV)
    parser.add_argument("--rebuild-venv", action="store_true")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="set OMP_NUM_THREADS/MKL_NUM_THREADS for both sides (default: torch's own choice)",
    )
    parser.add_argument("--timeout-s", type=float, default=1800.0, help="per run")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.timeout_s <= 0:
        parser.error(f"--timeout-s must be > 0, got {args.timeout_s}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    if not args.peer_only and not OURS.exists():
        print(
            f"peer_benchmarl: error: our side {OURS.relative_to(HERE.parent)} does not exist yet, "
            "so there is nothing to compare against; use --peer-only to run BenchMARL alone",
            file=sys.stderr,
        )
        return 2

    record: dict[str, Any] = {
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "argv": sys.argv,
        "quick": args.quick,
        "repeats": args.repeats,
        "threads": args.threads,
        "machine": _machine(),
        "ours_versions": _our_versions(),
        "runs": [],
        "summary": {},
    }
    env = dict(os.environ)
    if args.threads is not None:
        env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))

    exit_code = 0
    try:
        record["venv"] = ensure_venv(args.venv, rebuild=args.rebuild_venv)
        peer_python = str(_venv_python(Path(record["venv"]["path"])))
        for workload in args.workloads:
            quick = ["--quick"] if args.quick else []
            commands = {
                "peer": [peer_python, str(RUNNER), "--workload", workload, *quick],
                "ours": [
                    sys.executable, str(OURS), "--workload", workload, "--algo", "maddpg",
                    "--json", *quick, *(["--share-params"] if args.share_params else []),
                    *(["--other-actions", args.other_actions] if args.other_actions != "buffer" else []),
                ],
            }
            sides = ("peer",) if args.peer_only else ("peer", "ours")
            for repeat in range(args.repeats):
                for side in sides:
                    result = _run_json(
                        commands[side], env=env, timeout=args.timeout_s, side=f"{workload} {side}"
                    )
                    _log(
                        f"{workload} {side} #{repeat}: {result['frames']} frames in "
                        f"{result['wall_s']:.1f} s = {result['frames_per_s']:.0f} frames/s, "
                        f"final mean episode reward {result['final_mean_episode_reward']}"
                    )
                    record["runs"].append(
                        {"workload": workload, "repeat": repeat, "side": side, "result": result}
                    )
            record["summary"][workload] = summarize(
                [r for r in record["runs"] if r["workload"] == workload]
            )
    except BenchError as err:
        print(f"peer_benchmarl: error: {err}", file=sys.stderr)
        record["error"] = str(err)
        exit_code = 1
    peer_runs = [r for r in record["runs"] if r["side"] == "peer"]
    record["peer_versions"] = peer_runs[0]["result"].get("versions") if peer_runs else None
    record["finished"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
    record["machine"]["loadavg_at_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    _print_summary(record["summary"])
    print(f"wrote {args.out}")
    return exit_code


if __name__ == "__main__":
    sys.exit(main())
