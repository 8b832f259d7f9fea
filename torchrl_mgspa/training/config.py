"""`TrainConfig`: one frozen, validated description of a training run.

The defaults are the paper's Table tab_para (Adam, lr 0.01, adversary lr 0.005, γ 0.95, buffer 1e6,
2×64 ReLU, batch 1024, τ 0.01, 20 iteration steps, ε 0.5, 25-step episodes, 10k episodes). The update
schedule, which the paper does not give, follows its public code: one update round every 100 env
steps after a warm-up of 1024×25 transitions, each round one critic step and ``iterations`` actor (and
state-adversary) steps. The CLI and the Python API build the same dataclass, so both refuse the same
bad values with the same message.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["ALGOS", "BACKENDS", "NORMS", "OTHER_ACTIONS", "PERTURBATIONS", "TrainConfig"]

ALGOS = ("rmaac", "maddpg", "m3ddpg")
BACKENDS = ("mpe2", "vmas")
PERTURBATIONS = ("linear", "gaussian")
# NORMS is torchrl_mgspa.perturbations.NORMS, restated (a test checks) so that the config and
# `mgspa train --help` do not import torch.
NORMS = ("linf", "l2")
ADVERSARY_UPDATES = ("sequential", "simultaneous")
OTHER_ACTIONS = ("buffer", "policy")


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")


def _positive_int(name: str, value: Any, *, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")


def _finite(name: str, value: Any, *, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        lo = "" if low is None else (f"> {low}" if low_open else f">= {low}")
        hi = "" if high is None else (f"< {high}" if high_open else f"<= {high}")
        rng = " and ".join(x for x in (lo, hi) if x)
        raise ValueError(f"{name} must be a finite number{' ' + rng if rng else ''}; got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run. Frozen, JSON-serialisable, validated on creation.

    Args:
        algo: ``"rmaac"``, ``"maddpg"`` or ``"m3ddpg"``.
        scenario: a name accepted by :func:`torchrl_mgspa.envs.make_env` (``"cn"``, ``"simple_crypto_v3"``...).
        backend: ``"mpe2"`` or ``"vmas"``.
        num_envs: environments stepped together (vectorised on VMAS, serial on mpe2).
        perturbation: RMAAC's training format, ``"linear"`` (f1) or ``"gaussian"`` (f2).
        epsilon: radius of the state adversaries' set B(ε, s).
        sigma: σ of the Gaussian format f2.
        observation_noise: σ of Gaussian noise on the agents' observations in training, s + N(0, σ²I),
            for the algorithms without state adversaries (0 = clean, the default). It is the noise of
            RMAAC's f2 without the state adversaries' b (benchmark method ``MA-noise``, MADDPG at
            σ = 1): the actors read s + N(0, σ²I), the critics the true s, as RMAAC's do. Tests are
            unaffected (their condition sets their observations).
        norm: ``"linf"`` (box, the public code's choice) or ``"l2"`` (ball).
        episodes: training episodes.
        max_steps: steps per episode.
        seed: seeds torch, the envs and every noise source.
        history: observations stacked for history-dependent policies (paper: h = 4); 1 = Markov.
        lr: agents' actor and critic learning rate (Adam).
        adv_lr: state adversaries' learning rate (Adam).
        gamma: discount factor.
        batch_size: replay samples per gradient step.
        buffer_size: replay capacity in transitions (preallocated).
        tau: soft target-update rate.
        iterations: actor (and state-adversary) gradient steps per critic step.
        hidden: hidden units per layer; depth: hidden layers.
        share_params: one network per group for the actors, critics and state adversaries
            (BenchMARL's default) instead of one per agent (the paper's MADDPG, the default).
        frames_per_update: env frames collected between two update rounds.
        critic_steps: critic gradient steps per update round.
        warmup_frames: frames collected before the first update.
        action_noise: std of the agents' Gaussian exploration noise (in action units).
        adversary_noise: std of the state adversaries' exploration noise, as a fraction of ε.
        max_grad_norm: clip of the global gradient norm of each optimiser step, over all its parameters
            (every group's actors together, every critic together); the public code clips each
            variable of each agent instead (docs/algorithms.md). ``0`` disables it.
        eps_opp / eps_team: M3DDPG's step sizes for opponents' and teammates' actions.
        reg: RMAAC's regulariser path through the agent's policy (``False`` = the public code).
        critic_perturbation: the RMAAC critic reads every state adversary's b, q_i(s, a, b), as in
            the paper (default). ``False`` = q_i(s, a), the ablation (benchmark method ``RM1-qsa``):
            in MPE the true value does not depend on b once a is given, and the learned ∂q/∂b drives
            the state adversaries to ±ε; without it their gradient is only the path through the
            agent's policy, ∇_a q · ∇_s̃ π · ∇_b f · ∇_ω ρ (so it needs ``reg=True``). RMAAC only.
        actor_reg: weight of openai/maddpg's penalty on the actors' pre-squash outputs (keeps the
            deterministic actors out of tanh saturation; 0 disables it).
        adversary_update: RMAAC's actor and state-adversary steps, ``"simultaneous"`` (default: both
            gradients at the same point, as the paper's Algorithm writes them, from one
            forward/backward pass) or ``"sequential"`` (the adversary step sees the just-updated actor).
        other_actions: MADDPG's actor loss takes the other agents' actions from the replay sample
            (``"buffer"``, Lowe et al., the default) or from their current policies (``"policy"``,
            torchrl's DDPG and BenchMARL's MADDPG; with ``share_params`` the critic then runs once per
            sample in the actor loss instead of once per agent).
        checkpoint_every: episodes between checkpoints (``0`` = only at exit).
        save_buffer: checkpoint the replay buffer too (exact resume).
        log_trajectories: log per-step true/perceived positions (off in training by default).
        device: torch device.
    """

    algo: str = "rmaac"
    scenario: str = "cn"
    backend: str = "mpe2"
    num_envs: int = 1
    perturbation: str = "linear"
    epsilon: float = 0.5
    sigma: float = 1.0
    observation_noise: float = 0.0
    norm: str = "linf"
    episodes: int = 10_000
    max_steps: int = 25
    seed: int = 0
    history: int = 1
    lr: float = 0.01
    adv_lr: float = 0.005
    gamma: float = 0.95
    batch_size: int = 1024
    buffer_size: int = 1_000_000
    tau: float = 0.01
    iterations: int = 20
    hidden: int = 64
    depth: int = 2
    share_params: bool = False
    frames_per_update: int = 100
    critic_steps: int = 1
    warmup_frames: int = 1024 * 25
    action_noise: float = 0.1
    adversary_noise: float = 0.1
    max_grad_norm: float = 0.5
    eps_opp: float = 1e-3
    eps_team: float = 1e-5
    reg: bool = True
    critic_perturbation: bool = True
    actor_reg: float = 1e-3
    adversary_update: str = "simultaneous"
    other_actions: str = "buffer"
    checkpoint_every: int = 500
    save_buffer: bool = True
    log_trajectories: bool = False
    device: str = "cpu"
    scenario_kwargs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        _choice("algo", self.algo, ALGOS)
        _choice("backend", self.backend, BACKENDS)
        _choice("perturbation", self.perturbation, PERTURBATIONS)
        _choice("norm", self.norm, NORMS)
        _choice("adversary_update", self.adversary_update, ADVERSARY_UPDATES)
        _choice("other_actions", self.other_actions, OTHER_ACTIONS)
        if self.other_actions != "buffer" and self.algo != "maddpg":
            raise ValueError(f"other_actions={self.other_actions!r} is a MADDPG option; algo {self.algo!r} "
                             f"takes the other agents' actions from the buffer (other_actions='buffer')")
        if not isinstance(self.scenario, str) or not self.scenario:
            raise ValueError(f"scenario must be a non-empty string; got {self.scenario!r}")
        from torchrl_mgspa.envs.scenarios import resolve_scenario  # cheap: no torch import

        # stored canonical ("CN" -> "cn"), so runs of one scenario compare equal whatever the spelling
        object.__setattr__(self, "scenario", resolve_scenario(self.scenario, backend=self.backend).name)
        for name in ("num_envs", "episodes", "max_steps", "history", "batch_size", "buffer_size",
                     "iterations", "hidden", "depth", "frames_per_update", "critic_steps"):
            _positive_int(name, getattr(self, name))
        for name in ("warmup_frames", "checkpoint_every"):
            _positive_int(name, getattr(self, name), minimum=0)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0; got {self.seed!r}")
        _finite("epsilon", self.epsilon, low=0, low_open=True)
        _finite("sigma", self.sigma, low=0)
        _finite("observation_noise", self.observation_noise, low=0)
        if self.observation_noise > 0 and self.algo == "rmaac":
            raise ValueError(f"observation_noise={self.observation_noise!r} is for the algorithms without state "
                             f"adversaries (maddpg, m3ddpg); RMAAC's observations come from its state adversaries "
                             f"(--perturbation gaussian adds N(b, sigma^2 I)); leave observation_noise=0")
        _finite("lr", self.lr, low=0, low_open=True)
        _finite("adv_lr", self.adv_lr, low=0, low_open=True)
        _finite("gamma", self.gamma, low=0, high=1, high_open=True)
        _finite("tau", self.tau, low=0, high=1, low_open=True)
        _finite("action_noise", self.action_noise, low=0)
        _finite("adversary_noise", self.adversary_noise, low=0)
        _finite("max_grad_norm", self.max_grad_norm, low=0)
        _finite("eps_opp", self.eps_opp, low=0)
        _finite("eps_team", self.eps_team, low=0)
        _finite("actor_reg", self.actor_reg, low=0)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size ({self.batch_size}) must be <= buffer_size ({self.buffer_size})")
        for name in ("share_params", "reg", "critic_perturbation", "save_buffer", "log_trajectories"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False; got {getattr(self, name)!r}")
        if not self.critic_perturbation:
            if self.algo != "rmaac":
                raise ValueError(f"critic_perturbation=False is an RMAAC option (its critic q(s, a) without the "
                                 f"state adversaries' b); algo {self.algo!r} has no state adversaries and its "
                                 f"critic never reads b (leave critic_perturbation=True)")
            if not self.reg:
                raise ValueError("critic_perturbation=False with reg=False gives the state adversaries no gradient "
                                 "at all: with a q(s, a) critic their only gradient is the path through the "
                                 "agent's policy, which reg=False cuts (set reg=True or critic_perturbation=True)")
        if not isinstance(self.scenario_kwargs, dict):
            raise ValueError(f"scenario_kwargs must be a dict; got {type(self.scenario_kwargs).__name__}")

    @property
    def total_frames(self) -> int:
        return self.episodes * self.max_steps

    @property
    def has_state_adversaries(self) -> bool:
        """Only RMAAC trains state adversaries; the baselines train on clean observations."""
        return self.algo == "rmaac"

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; allowed keys are {sorted(known)}")
        return cls(**data)

    @classmethod
    def from_json(cls, path: str | Path) -> TrainConfig:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"cannot read a TrainConfig from {path}: {err}") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path} does not hold a JSON object")
        return cls.from_dict(data)
