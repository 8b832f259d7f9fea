"""The allowed range of every numeric flag of every subcommand, checked before any heavy import.

argparse turns ``--num-envs 1e20`` into an error already (not an int), but ``--num-envs
100000000000000000000``, ``--epsilon 1e308``, ``nan`` or ``inf`` pass it and used to end in an
out-of-memory error, an OverflowError with C++ frames, or a traceback minutes later. :func:`check`
refuses them in one line naming the flag and its range, so ``main`` answers in well under a second.

The ranges are those the code supports (an upper bound where a larger value would allocate without
bound or overflow an int64/float32); finer rules stay where they were (``TrainConfig``, ``evaluate``).
``tests/test_flag_ranges.py`` checks that every numeric flag of every subcommand is listed here.
"""

from __future__ import annotations

import argparse
import math

__all__ = ["LIMITS", "check"]

_BIG = 10**9
#: numpy's legacy seeding takes 32-bit seeds
_SEED = (0, 2**32 - 1)

#: subcommand -> flag destination -> (low, high, low is open); None leaves that side to the code
LIMITS: dict[str, dict[str, tuple[float | None, float | None, bool]]] = {
    "train": {
        "num_envs": (1, 4096, False), "episodes": (1, _BIG, False), "max_steps": (1, 10**5, False),
        "seed": (*_SEED, False), "history": (1, 64, False), "batch_size": (1, 10**6, False),
        "buffer_size": (1, 10**7, False), "iterations": (1, 10**4, False), "hidden": (1, 4096, False),
        "depth": (1, 64, False), "frames_per_update": (1, _BIG, False), "critic_steps": (1, 10**4, False),
        "warmup_frames": (0, _BIG, False), "checkpoint_every": (0, _BIG, False), "threads": (1, 1024, False),
        "epsilon": (0, 1e3, True), "sigma": (0, 1e3, False), "observation_noise": (0, 1e3, False),
        "lr": (0, 10, True), "adv_lr": (0, 10, True),
        "gamma": (0, 1, False), "tau": (0, 1, True), "action_noise": (0, 1e3, False),
        "adversary_noise": (0, 1e3, False), "max_grad_norm": (0, 1e6, False), "eps_opp": (0, 1e3, False),
        "eps_team": (0, 1e3, False), "actor_reg": (0, 1e3, False), "test_episodes": (0, 10**7, False),
    },
    "eval": {
        "epsilon": (0, 1e3, True), "sigma": (0, 1e3, False), "episodes": (1, 10**7, False),
        "num_envs": (1, 4096, False), "seed": (*_SEED, False), "attack_steps": (1, 10**4, False),
        "attack_step_size": (0, 10, True), "br_episodes": (1, 10**7, False),
        "br_episodes_per_round": (1, 10**5, False), "br_updates_per_round": (1, 10**5, False),
        "br_batch_size": (1, 10**6, False), "br_tol": (0, 1e3, False), "br_window": (1, 10**4, False),
        "threads": (1, 1024, False),
    },
    "rmaq": {
        "steps": (1, _BIG, False), "gamma": (0, 1, False), "lr": (0, 1, True), "epsilon": (0, 1e3, False),
        "episode_length": (1, 10**6, False), "explore": (0, 1, False), "seed": (*_SEED, False),
    },
    "bench": {
        "seeds": (1, 1000, False), "train_episodes": (1, _BIG, False), "eval_episodes": (1, 10**7, False),
        "br_episodes": (1, 10**7, False), "history": (0, 64, False), "workers": (1, 256, False),
    },
}


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def check(command: str, args: argparse.Namespace) -> None:
    """Raises ValueError naming the first numeric flag of ``args`` outside its range."""
    for dest, (low, high, low_open) in LIMITS.get(command, {}).items():
        value = getattr(args, dest, None)
        if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        ok = math.isfinite(value)
        if ok and low is not None:
            ok = value > low if low_open else value >= low
        if ok and high is not None:
            ok = value <= high
        if not ok:
            # The message names the side that failed (the lower bound for NaN), then the whole range.
            kind = "an integer" if isinstance(value, int) else "a finite number"
            below = math.isnan(value) or value == -math.inf or (low is not None and (value <= low if low_open else value < low))
            if below and low is not None:
                side = f"> {_fmt(low)}" if low_open else f">= {_fmt(low)}"
            else:
                side = f"<= {_fmt(high)}"
            rng = f"{'> ' if low_open else ''}{_fmt(low) if low is not None else '-inf'} to {_fmt(high) if high is not None else 'inf'}"
            shown = repr(value) if isinstance(value, float) or abs(value) < 10**15 else f"{value:.3e}"
            raise ValueError(f"--{dest.replace('_', '-')} must be {kind} {side}; got {shown} (allowed: {rng})")
