"""Did training help? A trained run's test reward beside its untrained networks', on the same test seeds.

:func:`compare_to_untrained` is what ``mgspa train`` prints after a run: per team, the deterministic
test reward of

- the trained policy, clean;
- the untrained policy (the networks a run of the same config and seed starts from, rebuilt by
  :func:`~torchrl_mgspa.training.build.build_components`), clean;
- for runs with state adversaries (RMAAC): both policies under the run's own trained state adversaries
  (``attack="trained"``: f1 within ε, deterministic),

each row the same test episodes (same env seeds, so the rows are paired episode by episode), with
standard errors of the means and of the paired differences. The test episodes are written to
``RUN/eval/compare-*.mcap`` (``/eval/episode``) and read back from there, so
:func:`~torchrl_mgspa.evaluation.evaluate` is used unchanged.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

__all__ = ["UNTRAINED_DIR", "compare_to_untrained", "format_comparison", "mean_se"]

#: the untrained networks' weights directory inside a run directory (config.json + weights.pt)
UNTRAINED_DIR = "untrained"


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (sample standard deviation / √n; 0 for one value)."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan
    m = sum(values) / n
    if n == 1:
        return m, 0.0
    var = sum((v - m) ** 2 for v in values) / (n - 1)
    return m, math.sqrt(var / n)


def _episode_team_rewards(log: Path) -> dict[str, list[float]]:
    from torchrl_mgspa.loggers.reader import read_mcap

    out: dict[str, list[float]] = {}
    for rec in read_mcap(log).records("/eval/episode"):
        for g, v in rec["team_reward"].items():
            out.setdefault(g, []).append(float(v))
    return out


def write_untrained(run_dir: str | Path) -> Path:
    """Writes ``RUN/untrained/``: the networks a run of RUN's config and seed starts from."""
    import torch

    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.build import build_components
    from torchrl_mgspa.training.checkpoint import save_weights

    run_dir = Path(run_dir)
    cfg = TrainConfig.from_json(run_dir / "config.json")
    state = torch.random.get_rng_state()
    try:
        parts = build_components(cfg)  # seeds torch with cfg.seed: the very networks training began with
        target = run_dir / UNTRAINED_DIR
        save_weights(parts.loss, target, config=cfg, episodes_trained=0)
        parts.env.close()
    finally:
        torch.random.set_rng_state(state)
    return target


def compare_to_untrained(run_dir: str | Path, *, episodes: int = 100, seed: int | None = None,
                         num_envs: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Tests a trained run and its untrained networks on the same seeds; see the module docstring.

    Args:
        run_dir: a directory written by ``mgspa train``.

    Keyword Args:
        episodes: test episodes per row.
        seed: the test seed (default ``10_000 + the run's seed``, the benchmark's test seeds).
        num_envs: test episodes played side by side (default ``min(episodes, 50)``).
        progress: a tqdm bar over the rows.

    Returns:
        ``{"episodes", "seed", "num_envs", "attacked": bool, "teams": {group: {row: {"mean", "se"}}}}``
        with rows ``trained_clean``, ``untrained_clean``, ``diff_clean`` (trained − untrained, paired)
        and, when the run has state adversaries, ``trained_attacked``, ``untrained_attacked``,
        ``diff_attacked``.
    """
    from torchrl_mgspa.evaluation.protocol import evaluate
    from torchrl_mgspa.training import TrainConfig

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"test episodes must be an integer >= 1; got {episodes!r}")
    run_dir = Path(run_dir)
    cfg = TrainConfig.from_json(run_dir / "config.json")
    seed = 10_000 + cfg.seed if seed is None else seed
    num_envs = min(episodes, 50) if num_envs is None else num_envs
    untrained = write_untrained(run_dir)
    attacked = cfg.has_state_adversaries
    jobs = [("trained_clean", run_dir, "none"), ("untrained_clean", untrained, "none")]
    if attacked:
        jobs += [("trained_attacked", run_dir, "trained"), ("untrained_attacked", untrained, "trained")]
    eval_dir = run_dir / "eval"
    eval_dir.mkdir(exist_ok=True)
    rewards: dict[str, dict[str, list[float]]] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="testing trained vs untrained", unit="row", leave=False)
    try:
        for row, path, attack in jobs:
            log = eval_dir / f"compare-{row}-s{seed}.mcap"
            if log.exists():
                log.unlink()
            evaluate(path, attack=attack, episodes=episodes, seed=seed, num_envs=num_envs, log_path=log,
                     adversary_from=run_dir if attack == "trained" else None)
            rewards[row] = _episode_team_rewards(log)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    teams: dict[str, dict[str, dict[str, float]]] = {}
    for g in rewards["trained_clean"]:
        t = teams[g] = {}
        for cond in ("clean", "attacked") if attacked else ("clean",):
            tr, un = rewards[f"trained_{cond}"][g], rewards[f"untrained_{cond}"][g]
            for row, vals in ((f"trained_{cond}", tr), (f"untrained_{cond}", un),
                              (f"diff_{cond}", [a - b for a, b in zip(tr, un)])):
                m, se = mean_se(vals)
                t[row] = {"mean": m, "se": se}
    return {"episodes": episodes, "seed": seed, "num_envs": num_envs, "attacked": attacked,
            "epsilon": cfg.epsilon if attacked else None, "untrained": str(untrained), "teams": teams}


def _pm(x: dict[str, float], sign: bool = False) -> str:
    return f"{x['mean']:+.2f} ± {x['se']:.2f}" if sign else f"{x['mean']:.2f} ± {x['se']:.2f}"


def format_comparison(c: dict[str, Any]) -> list[str]:
    """The lines ``mgspa train`` prints for :func:`compare_to_untrained`'s result."""
    lines = [f"test reward per team, deterministic policies, {c['episodes']} episodes per cell on the same "
             f"test seeds (seed {c['seed']}, {c['num_envs']} side by side), mean ± standard error:"]
    head = ["clean"] + ([f"under the run's state adversaries (ε {c['epsilon']})"] if c["attacked"] else [])
    conds = ["clean", "attacked"] if c["attacked"] else ["clean"]
    w, col = 24, 18
    for g, t in c["teams"].items():
        lines.append(f"  {'team ' + g:<{w}}" + "".join(f"{h:<{col}}" for h in head).rstrip())
        for label, key, sign in (("trained policy", "trained", False), ("untrained policy", "untrained", False),
                                 ("trained − untrained", "diff", True)):
            lines.append(f"    {label:<{w - 2}}" + "".join(f"{_pm(t[f'{key}_{k}'], sign):<{col}}" for k in conds).rstrip())
    if not c["attacked"]:
        lines.append("  (no state adversaries in this run: test it under RMAAC's with "
                     "mgspa eval RUN --attack trained --adversary-from RMAAC_RUN)")
    lines.append("  trained − untrained is paired by test episode; a difference within about 2 standard errors "
                 "of 0 is no evidence that training helped")
    return lines
