"""The paper's testing protocol: trained agents, deterministic actions, N episodes under an attack.

Attacks (``attack=``):

- ``none``: the clean environment.
- ``random``: the paper's "randomly perturbed" environment, s + N(0, 1) (f5 with σ = 1).
- ``fixed-gaussian``: f5 with the given σ (the σ sweep).
- ``uniform``: f4, s + U(−ε, ε).
- ``trained``: the "optimally perturbed" environment: the run's own trained state adversaries (or
  those of ``adversary_from``, the paper's way of attacking the baselines with RMAAC's adversaries),
  deterministic, f1 within ε.
- ``trained-gaussian``: the same with f2, s + N(b, σ²I) (σ of the attacking run): the "optimally
  perturbed" environment of RMAAC trained with f2.
- ``laplace``: f6, s + Laplace(b, 1), b from the trained state adversaries.
- ``non-optimal``: f3, s + N(b, 1) with b from an EARLIER snapshot of the trained state adversaries
  (the one saved nearest to half of the training episodes).

Worst-case attacks within the same ε-set, implemented in :mod:`torchrl_mgspa.evaluation.attacks`:

- ``best-response``: a FRESH state adversary per group trained against the frozen agents alone
  (reward −r) until its reward plateaus, then used deterministically (f1).
- ``critic``: PGD on s̃ ∈ B(ε, s) minimising the agent's own critic q_i(s, π(s̃), ...).
- ``mad``: PGD maximising ‖π(s̃) − π(s)‖² (SA-MDP's MAD attack).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mgspa.evaluation.attacks import WORST_CASE_ATTACKS, build_attack_env
from torchrl_mgspa.training.build import build_components, build_env, build_psets
from torchrl_mgspa.training.checkpoint import (
    WEIGHTS_FILE, check_finite, is_network_entry, load_checkpoint, load_weights, safe_torch_load,
)
from torchrl_mgspa.training.config import TrainConfig

__all__ = ["ATTACK_CHOICES", "LoadedRun", "PAPER_ATTACKS", "WORST_CASE_ATTACKS", "evaluate", "load_run",
           "play_episodes", "team_returns"]

PAPER_ATTACKS = ("none", "random", "trained", "trained-gaussian", "uniform", "fixed-gaussian", "laplace", "non-optimal")
ATTACK_CHOICES = PAPER_ATTACKS + WORST_CASE_ATTACKS
_USES_ADVERSARY = ("trained", "trained-gaussian", "laplace", "non-optimal")


class LoadedRun:
    """A trained run restored from its directory: config, modules (loss owns all parameters)."""

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        has_ckpt = (self.run_dir / "checkpoint.pt").is_file()
        has_weights = (self.run_dir / WEIGHTS_FILE).is_file()
        if not (self.run_dir / "config.json").is_file() or not (has_ckpt or has_weights):
            raise ValueError(f"{self.run_dir} is not a training run (no config.json and checkpoint.pt, "
                             f"nor a weights directory with config.json and {WEIGHTS_FILE})")
        self.config = TrainConfig.from_json(self.run_dir / "config.json")
        self.parts = build_components(self.config)
        if has_ckpt:
            ckpt = load_checkpoint(self.run_dir / "checkpoint.pt",
                                   expected={"algo": self.config.algo, "scenario": self.config.scenario})
            check_finite(ckpt["loss"], f"checkpoint {self.run_dir / 'checkpoint.pt'}")
            self.parts.loss.load_state_dict(ckpt["loss"])
            self.episodes_trained = ckpt["counters"]["episodes"]
        else:
            # A weights directory (save_weights: the benchmark store) holds the online networks only.
            data = load_weights(self.run_dir / WEIGHTS_FILE)
            check_finite(data["loss"], f"weights file {self.run_dir / WEIGHTS_FILE}")
            # Compared by key here: load_state_dict(strict=False) does not list the missing entries
            # of TensorDictParams. Value-estimator buffers (gamma, ...) come from the config, under
            # whichever layout wrote them.
            want = {k for k in self.parts.loss.state_dict() if is_network_entry(k)}
            have = {k for k in data["loss"] if is_network_entry(k)}
            wrong = sorted(want ^ have)
            if wrong:
                raise ValueError(f"{self.run_dir / WEIGHTS_FILE} does not fit the run's config.json "
                                 f"({len(wrong)} entries differ, e.g. {wrong[0]})")
            self.parts.loss.load_state_dict({k: data["loss"][k] for k in have}, strict=False)
            self.episodes_trained = int(data["episodes_trained"])

    @property
    def has_state_adversaries(self) -> bool:
        return bool(self.parts.adversaries)

    def snapshot_adversaries(self, which: str = "middle") -> dict:
        """State adversaries from a snapshot saved during training (f3's "non-optimal" adversary)."""
        snaps = sorted((self.run_dir / "adversary_snapshots").glob("ep*.pt"),
                       key=lambda p: int(p.stem[2:]))
        if not snaps:
            raise ValueError(f"{self.run_dir} has no adversary snapshots (only RMAAC runs save them)")
        target = self.episodes_trained / 2
        path = min(snaps, key=lambda p: abs(int(p.stem[2:]) - target)) if which == "middle" else snaps[0]
        state = safe_torch_load(path, "adversary snapshot")
        if not isinstance(state, dict) or set(state) != set(self.parts.adversaries):
            raise ValueError(f"adversary snapshot {path} does not hold this run's state adversaries")
        advs = {}
        import copy

        for g, adv in self.parts.adversaries.items():
            snap = copy.deepcopy(adv)
            if isinstance(state[g], dict):
                check_finite(state[g], f"adversary snapshot {path}")
            try:
                snap.load_state_dict(state[g])
            except (RuntimeError, TypeError, KeyError, AttributeError) as err:
                raise ValueError(f"adversary snapshot {path} does not fit the run's state adversaries "
                                 f"({type(err).__name__})") from None
            advs[g] = snap
        return advs


def load_run(run_dir: str | Path) -> LoadedRun:
    return LoadedRun(run_dir)


def _take_opponents(run: LoadedRun, opponents: LoadedRun, team: str) -> None:
    """Every group of ``run`` except ``team`` gets the actor parameters of ``opponents`` (in place:
    the run's policy shares them)."""
    groups = sorted(run.parts.actors)
    if team not in run.parts.actors:
        raise ValueError(f"team must be one of {', '.join(groups)} (the groups of {run.run_dir}); got {team!r}")
    same = (opponents.config.scenario, opponents.config.backend, opponents.config.history) == (
        run.config.scenario, run.config.backend, run.config.history)
    if not same or sorted(opponents.parts.actors) != groups:
        raise ValueError(f"opponents_from {opponents.run_dir} must be a run of the same scenario, backend and history "
                         f"as {run.run_dir} ({run.config.scenario}/{run.config.backend}, history {run.config.history}); "
                         f"got {opponents.config.scenario}/{opponents.config.backend}, history {opponents.config.history}")
    for g in groups:
        if g == team:
            continue
        try:
            run.parts.actors[g].load_state_dict(opponents.parts.actors[g].state_dict())
        except RuntimeError as err:  # e.g. other hidden sizes
            raise ValueError(f"the {g!r} actors of opponents_from {opponents.run_dir} do not fit {run.run_dir}'s "
                             f"({str(err).splitlines()[0]})") from None


def team_returns(rollout: TensorDictBase, groups: Iterable[str]) -> dict[str, torch.Tensor]:
    """Episode reward per team: Σ_t mean over the team's agents, one value per env."""
    out = {}
    for g in groups:
        r = rollout.get(("next", g, "reward"))  # (*B, T, n, 1)
        out[g] = r.squeeze(-1).mean(-1).sum(-1).reshape(-1)
    return out


def play_episodes(env: EnvBase, policy: Callable | None, episodes: int, *, max_steps: int) -> Iterator[TensorDictBase]:
    """The test protocol's episodes, in order: exactly ``episodes`` rollouts of shape ``(T,)``.

    Actions are deterministic (the exploration modules are identity in that mode) and no gradient is
    kept. ``env`` may play E episodes side by side; the surplus of the last batch is dropped. With
    ``policy=None`` torchrl's rollout draws ``env.rand_action()``.
    """
    ep = 0
    while ep < episodes:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            batch = env.rollout(max_steps, policy, break_when_any_done=True)
        # (E, T) for E side-by-side envs: build_env batches every env, one mpe2 env as E = 1
        for e in range(min(batch.shape[0], episodes - ep)):
            yield batch[e]
            ep += 1


def evaluate(
    run_dir: str | Path,
    *,
    attack: str = "none",
    epsilon: float | None = None,
    sigma: float | None = None,
    episodes: int = 400,
    seed: int = 0,
    adversary_from: str | Path | None = None,
    log_path: str | Path | None = None,
    trajectories: bool = False,
    attack_options: dict[str, Any] | None = None,
    random_actions: bool = False,
    num_envs: int = 1,
    opponents_from: str | Path | None = None,
    team: str | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Mean and variance of the episode reward per team of a trained run under one attack.

    Args:
        run_dir: a directory written by ``mgspa train``.

    Keyword Args:
        attack: one of :data:`ATTACK_CHOICES`.
        epsilon: ε of the attack's set (default: the run's training ε).
        sigma: σ of ``fixed-gaussian`` (default 1).
        episodes: test episodes (paper: 400 of 25 steps).
        seed: seeds the env and the attack's noise.
        adversary_from: take the state adversaries of this run (same scenario) for
            ``trained``/``laplace``/``non-optimal``.
        log_path: write the test episodes to this MCAP file (``/eval/episode``).
        trajectories: also log per-step true and perceived positions (``/eval/trajectory``).
        attack_options: options of the worst-case attacks: ``steps``, ``step_size`` (fraction of ε),
            ``random_start`` for ``critic``/``mad``; the fields of
            :class:`~torchrl_mgspa.evaluation.attacks.BestResponseOptions` for ``best-response``.
        random_actions: act uniformly at random within the action spec instead of with the run's
            actors (a reference: what no learning scores); only with ``attack="none"``.
        num_envs: test episodes played side by side (the backend's vectorised env); every attack
            then works on the whole batch at once, which makes a test many times faster. The
            episodes (and so the figures) depend on it: compare results made with the same value.
        opponents_from: every group except ``team`` acts with the actors of this run (same scenario,
            same observation layout) instead of ``run_dir``'s: one team tested against other
            opponents. The benchmark's learning check for team games plays each trained team against
            the untrained networks of the same seed.
        team: the group that keeps ``run_dir``'s actors; required with ``opponents_from`` only.
        progress: show a tqdm bar over the test episodes (on stderr).

    Returns:
        ``{"attack", "episodes", "seed", "epsilon", "sigma", "teams": {group: {"mean_reward",
        "var_reward"}}, ...}``.
    """
    if attack not in ATTACK_CHOICES:
        raise ValueError(f"attack must be one of {', '.join(ATTACK_CHOICES)}; got {attack!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1; got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0; got {seed!r}")
    if epsilon is not None and (not math.isfinite(epsilon) or epsilon <= 0):
        raise ValueError(f"epsilon must be a finite number > 0; got {epsilon!r}")
    if sigma is not None and (not math.isfinite(sigma) or sigma < 0):
        raise ValueError(f"sigma must be a finite number >= 0; got {sigma!r}")
    if attack_options and attack not in WORST_CASE_ATTACKS:
        raise ValueError(f"attack_options apply to --attack {', '.join(WORST_CASE_ATTACKS)} only; got attack {attack!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be an integer >= 1; got {num_envs!r}")
    if random_actions and attack != "none":
        raise ValueError(f"random_actions=True takes attack 'none' only (random actions see no observation); got {attack!r}")
    if (opponents_from is None) != (team is None):
        raise ValueError("opponents_from and team go together: give both (team = the group that keeps the run's "
                         f"actors) or neither; got opponents_from={opponents_from!r}, team={team!r}")
    if opponents_from is not None and random_actions:
        raise ValueError("random_actions=True uses no actors, so opponents_from does not apply")
    run = load_run(run_dir)
    if opponents_from is not None:
        _take_opponents(run, load_run(opponents_from), team)
    cfg = run.config.replace(num_envs=num_envs)
    if epsilon is not None:
        cfg = cfg.replace(epsilon=epsilon)
    source = run
    if adversary_from is not None:
        source = load_run(adversary_from)
        if source.config.scenario != cfg.scenario or source.config.backend != cfg.backend:
            raise ValueError(
                f"--adversary-from {adversary_from} was trained on {source.config.scenario}/{source.config.backend}, "
                f"but {run_dir} on {cfg.scenario}/{cfg.backend}; the state adversaries must come from the same scenario")
    adversaries = {}
    if attack in _USES_ADVERSARY:
        if not source.has_state_adversaries:
            raise ValueError(
                f"--attack {attack} needs trained state adversaries, and {source.run_dir} ({source.config.algo}) has "
                f"none; pass --adversary-from RUN_DIR of an RMAAC run on {cfg.scenario}")
        adversaries = source.snapshot_adversaries() if attack == "non-optimal" else source.parts.adversaries
        if epsilon is not None:
            # A trained adversary's ε is part of its squash; evaluating at another ε rescales b into the new set.
            for g, adv in adversaries.items():
                adv.pset.epsilon.fill_(epsilon)
    noise_sigma = 1.0 if attack in ("random", "non-optimal") else (1.0 if sigma is None else sigma)
    if attack == "trained-gaussian":
        noise_sigma = source.config.sigma if sigma is None else sigma
    torch.manual_seed(seed)
    policy = None if random_actions else run.parts.policy  # None: torchrl's rollout draws env.rand_action()
    groups = list(run.parts.specs)
    returns: dict[str, list[float]] = {g: [] for g in groups}
    logger = None
    if log_path is not None:
        from torchrl_mgspa.loggers import MCAPLogger

        logger = MCAPLogger("eval", Path(log_path).parent, path=log_path)
        logger.log_config({"run": str(run_dir), "attack": attack, "epsilon": cfg.epsilon, "sigma": noise_sigma,
                           "episodes": episodes, "seed": seed, "adversary_from": str(adversary_from or ""),
                           "attack_options": dict(attack_options or {})})
    attack_info: dict[str, Any] = {}
    env = None
    bar = None
    try:
        if attack in WORST_CASE_ATTACKS:
            env, attack_info = build_attack_env(run, cfg, attack, seed=seed, options=attack_options, logger=logger)
        else:
            psets = build_psets(cfg, run.parts.specs)
            mode = {"none": "none", "random": "fixed-gaussian", "fixed-gaussian": "fixed-gaussian",
                    "uniform": "uniform", "trained": "adversary", "trained-gaussian": "gaussian",
                    "laplace": "laplace", "non-optimal": "gaussian"}[attack]
            env = build_env(cfg, psets=psets, adversaries=adversaries or None, attack=mode, sigma=noise_sigma,
                            seed=seed)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=episodes, unit="ep", desc=f"test ({attack})", dynamic_ncols=True, leave=False)
        for ep, rollout in enumerate(play_episodes(env, policy, episodes, max_steps=cfg.max_steps)):
            for g, v in team_returns(rollout, groups).items():
                returns[g].append(float(v))
            if logger is not None:
                from torchrl_mgspa.loggers import episode_record_from_tensordict

                logger.log_episode(episode_record_from_tensordict(
                    rollout, episode=ep, frames=(ep + 1) * rollout.shape[0], groups=groups,
                    perturbation_norm=cfg.norm), topic="/eval/episode")
                if trajectories:
                    from torchrl_mgspa.loggers import trajectory_record_from_tensordict

                    for t in range(rollout.shape[0]):
                        logger.log_trajectory(trajectory_record_from_tensordict(
                            rollout[t], episode=ep, step=t, scenario=_mpe2_module(cfg), groups=groups))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if env is not None:
            env.close()
        if logger is not None:
            logger.finish()
    teams = {}
    for g, vals in returns.items():
        t = torch.tensor(vals, dtype=torch.float64)
        teams[g] = {"mean_reward": float(t.mean()), "var_reward": float(t.var(unbiased=False))}
    return {
        "run": str(run_dir),
        "algo": run.config.algo,
        "scenario": cfg.scenario,
        "attack": attack,
        "episodes": episodes,
        "seed": seed,
        "epsilon": cfg.epsilon if attack in ("uniform", "trained", "trained-gaussian", "laplace", "non-optimal")
        + WORST_CASE_ATTACKS else None,
        "sigma": noise_sigma if attack in ("random", "fixed-gaussian", "non-optimal", "trained-gaussian") else None,
        "random_actions": random_actions,
        "num_envs": num_envs,
        "adversary_from": str(adversary_from) if adversary_from is not None else None,
        "opponents_from": str(opponents_from) if opponents_from is not None else None,
        "team": team,
        "teams": teams,
        "log": str(log_path) if log_path is not None else None,
        **attack_info,
    }


def _mpe2_module(cfg: TrainConfig) -> str:
    from torchrl_mgspa.envs import resolve_scenario

    spec = resolve_scenario(cfg.scenario)
    return spec.based_on_name or spec.mpe2_module_name
