"""Worst-case attacks no one trained against: a fresh best-response state adversary, and the critic
and MAD gradient attacks of single-agent robust RL (Zhang et al., SA-MDP, NeurIPS 2020).

All three stay inside the run's own set B(ε) (its ``PerturbationSet``: same ε, norm and feature
mask), so their numbers sit beside the paper's "optimal" attack on equal terms.

- ``best-response`` (:func:`train_best_response`): the agents are frozen (deterministic) and become
  part of the environment; one FRESH :class:`~torchrl_mgspa.modules.StateAdversary` per group is
  trained against them alone with reward −r (adversary ĩ receives −r^i, as in the paper). It is
  MADDPG played by the state adversaries: each has its own centralised critic Q_ĩ(s, b) over every
  group's true observation and every state adversary's b, TD(0) on −r, and the deterministic policy
  gradient through Q_ĩ. We reuse :class:`~torchrl_mgspa.objectives.MADDPGLoss` with its keys set to
  (observation = ``true_observation``, action = ``perturbation``, reward = ``attacker_reward``), a
  torchrl ``Collector``, a ``TensorDictReplayBuffer`` and ``SoftUpdate``. Training stops on a
  documented plateau rule (:class:`BestResponseOptions`) or at its episode budget.
- ``critic`` (:class:`GradientAttack` with ``objective="critic"``): at every step, PGD on the
  perceived observation s̃ ∈ B(ε, s) to MINIMISE the agent's own critic q_i(s, π(s̃), ...), where
  the critic reads the true s and the joint action (RMAAC critics also read b = s̃ − s). Agent i's
  s̃_i only gets the gradient of q_i: the other agents' actions enter q_i detached.
- ``mad`` (:class:`GradientAttack` with ``objective="mad"``): PGD to MAXIMISE ‖π_i(s̃_i) − π_i(s_i)‖².

How the gradient attacks plug in: :class:`GradientAttack` is a torchrl ``Transform`` appended AFTER a
``StatePerturbation(attack="none")`` (which has moved s to ``(g, "true_observation")``); at reset and
at every step it runs the PGD with the agents' own actor modules and overwrites
``(g, "observation")`` with s̃ and ``(g, "perturbation")`` with b = s̃ − s. Any unchanged policy
reading ``(g, "observation")`` is then attacked. The PGD needs the agent's current single
observation, so history-dependent runs (``history > 1``) are refused for critic/MAD (the best
response works with them: its state adversary acts before the frame stacking).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mgspa.objectives.common import as_rows, replace_own
from torchrl_mgspa.perturbations import PerturbationSet

__all__ = [
    "BestResponseOptions", "GRADIENT_OBJECTIVES", "GradientAttack", "WORST_CASE_ATTACKS", "build_attack_env",
    "critic_value", "train_best_response",
]

#: The worst-case attacks this module adds to ``mgspa eval --attack`` (the same ε-set, no one trained
#: against them); :data:`torchrl_mgspa.evaluation.ATTACK_CHOICES` is every attack.
WORST_CASE_ATTACKS = ("best-response", "critic", "mad")
GRADIENT_OBJECTIVES = ("critic", "mad")


def _check_pos_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")
    return value


def _check_pos_float(name: str, value: Any, *, allow_zero: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}; got {value!r}")
    return float(value)


# ---------------------------------------------------------------------------------------------- critic values
def critic_value(loss, s: Mapping[str, torch.Tensor], a: Mapping[str, torch.Tensor],
                 b: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
    """Σ_g Σ_i q_i(s, a_i, a_{-i}.detach()[, b_i, b_{-i}.detach()]) with the run's ONLINE critics.

    Row i of group g's critic gets agent i's own action (and own b) with its graph and every other
    agent's detached, so d/ds̃_i of the sum is dq_i/ds̃_i only (the critics' rows are independent, see
    :class:`~torchrl_mgspa.modules.critics.CentralisedCritic`). ``s``, ``a``, ``b`` map group ->
    ``(*B, n_g, d)``. The critics' parameters are used detached: nothing accumulates in them.
    """
    params = loss.value_network_params.detach()
    total = 0.0
    for g in loss.groups:
        n_g = s[g].shape[-2]
        batch = s[g].shape[:-2]
        td = TensorDict({}, batch_size=batch)
        for h in loss.groups:
            td.set(loss.group_key(h, "true_observation"), s[h].detach())
            rows_a = as_rows(a[h].detach(), n_g)
            td.set(loss.group_key(h, "action"), replace_own(rows_a, a[h]) if h == g else rows_a)
            if b is not None:
                rows_b = as_rows(b[h].detach(), n_g)
                td.set(loss.group_key(h, "perturbation"), replace_own(rows_b, b[h]) if h == g else rows_b)
        critic = loss.value_network[g]
        with params.to_module(loss.value_network, preserve_module_state=False):
            critic(td)
        total = total + td.get(loss.group_key(g, "state_action_value")).sum()
    return total


class GradientAttack(Transform):
    """PGD on the perceived observation inside B(ε, s): the critic attack or the MAD attack.

    Append it after a ``StatePerturbation(psets, attack="none")``. For every group it reads the true
    observation s (``(g, "true_observation")``), starts from a random point of the set (seeded; the
    MAD objective has zero gradient at b = 0), takes ``steps`` projected steps of size
    ``step_size · ε`` (sign of the gradient for the L∞ box, the normalised gradient for the L2 ball,
    as in SA-MDP's PGD) and writes s̃ = s + b and b.

    Args:
        psets: ``{group: PerturbationSet}`` of the run (ε, norm, mask).
        actors: ``{group: actor}``: the agents' deterministic actors, reading ``(g, "observation")``
            and writing ``(g, "action")``.

    Keyword Args:
        objective: ``"critic"`` (minimise Σ_i q_i(s, π(s̃)...)) or ``"mad"`` (maximise Σ_i ‖π_i(s̃_i) − π_i(s_i)‖²).
        loss: the run's loss module (its online critics); required for ``"critic"``.
        with_perturbation: the critics also read b (RMAAC's q(s, a, b)).
        steps: PGD steps (default 10, as SA-MDP).
        step_size: step as a fraction of ε (default 0.25).
        random_start: start from a uniform point of the set (default True).
        seed: seed of the random start.

    Examples:
        >>> env = build_env(cfg, attack="none")  # doctest: +SKIP
        >>> env.append_transform(GradientAttack(psets, actors, objective="mad"))  # doctest: +SKIP
    """

    def __init__(
        self,
        psets: Mapping[str, PerturbationSet],
        actors: Mapping[str, TensorDictModuleBase],
        *,
        objective: str = "critic",
        loss: Any = None,
        with_perturbation: bool = False,
        steps: int = 10,
        step_size: float = 0.25,
        random_start: bool = True,
        seed: int = 0,
    ) -> None:
        if objective not in GRADIENT_OBJECTIVES:
            raise ValueError(f"objective must be one of {', '.join(GRADIENT_OBJECTIVES)}; got {objective!r}")
        if objective == "critic" and loss is None:
            raise ValueError("objective='critic' needs loss= (the run's loss module, which owns its critics)")
        if not psets or set(psets) != set(actors):
            raise ValueError(f"psets and actors must name the same groups; got {sorted(psets)} and {sorted(actors)}")
        self.groups = sorted(psets)
        super().__init__(
            in_keys=[(g, "true_observation") for g in self.groups],
            out_keys=[(g, k) for g in self.groups for k in ("observation", "perturbation")],
        )
        self.objective = objective
        self.steps = _check_pos_int("steps", steps)
        self.step_size = _check_pos_float("step_size", step_size)
        self.random_start = bool(random_start)
        self.with_perturbation = bool(with_perturbation)
        self.psets = dict(psets)
        # Plain attributes, not submodules: the actors/critics belong to the run, not to the env.
        self.__dict__["_actors"] = dict(actors)
        self.__dict__["_loss"] = loss
        self._generator = torch.Generator().manual_seed(_check_pos_int("seed", seed, minimum=0))

    def _start(self, g: str, s: torch.Tensor) -> torch.Tensor:
        pset = self.psets[g]
        if not self.random_start:
            return torch.zeros_like(s)
        u = torch.rand(s.shape, generator=self._generator, dtype=s.dtype) * 2 - 1
        eps = pset._eps(s)
        if pset.norm == "linf":
            return pset.project(u * eps)
        return pset.project(u / u.norm(dim=-1, keepdim=True).clamp_min(1e-12) * eps * torch.rand(
            (*s.shape[:-1], 1), generator=self._generator, dtype=s.dtype))

    def _actions(self, obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for g in self.groups:
            x = obs[g]
            td = TensorDict({(g, "observation"): x}, batch_size=x.shape[:-2])
            out[g] = self._actors[g](td).get((g, "action"))
        return out

    def objective_value(self, s: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor],
                        clean_actions: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The quantity the attack MINIMISES (critic: Σ q; MAD: −Σ ‖π(s̃) − π(s)‖²)."""
        a = self._actions({g: s[g] + b[g] for g in self.groups})
        if self.objective == "critic":
            return critic_value(self._loss, s, a, b if self.with_perturbation else None)
        clean = clean_actions if clean_actions is not None else self._actions(s)
        return -sum((a[g] - clean[g].detach()).pow(2).sum() for g in self.groups)

    def attack(self, s: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """b for true observations ``s`` (group -> ``(*B, n_g, d)``), each b in its group's set."""
        s = {g: s[g].detach() for g in self.groups}
        with torch.enable_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            clean = {g: v.detach() for g, v in self._actions(s).items()} if self.objective == "mad" else None
            b = {g: self._start(g, s[g]).requires_grad_(True) for g in self.groups}
            for _ in range(self.steps):
                value = self.objective_value(s, b, clean)
                grads = torch.autograd.grad(value, [b[g] for g in self.groups], allow_unused=True)
                new = {}
                for g, grad in zip(self.groups, grads):
                    pset = self.psets[g]
                    grad = torch.zeros_like(b[g]) if grad is None else grad
                    if pset.norm == "linf":
                        direction = grad.sign()
                    else:
                        direction = grad / grad.norm(dim=-1, keepdim=True).clamp_min(1e-12)
                    step = self.step_size * pset._eps(s[g])
                    new[g] = pset.project(b[g].detach() - step * direction).requires_grad_(True)
                b = new
        return {g: v.detach() for g, v in b.items()}

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        s = {g: next_tensordict.get((g, "true_observation")) for g in self.groups}
        b = self.attack(s)
        for g in self.groups:
            next_tensordict.set((g, "perturbation"), b[g])
            next_tensordict.set((g, "observation"), s[g] + b[g])
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def extra_repr(self) -> str:
        return f"objective={self.objective!r}, steps={self.steps}, step_size={self.step_size}·ε"


# ---------------------------------------------------------------------------------------------- best response
@dataclass(frozen=True)
class BestResponseOptions:
    """Budget and plateau rule of the fresh state adversary.

    Training proceeds in rounds: collect ``episodes_per_round`` episodes with the frozen deterministic
    agents and the exploring state adversaries, then (once the buffer holds ``batch_size``
    transitions) ``updates_per_round`` × (one critic step, one state-adversary step, one soft
    target update). Plateau rule: let R_k be the state adversaries' mean episode return (−Σ_teams
    team reward) of round k, and M the mean of the last ``window`` rounds, M' that of the ``window``
    rounds before. Stop when, after at least ``min_rounds`` rounds, (M − M') / max(|M'|, 1) <
    ``tol``, or when ``max_episodes`` episodes were collected (whichever comes first). The result
    says which.

    Args:
        max_episodes: training budget in episodes.
        episodes_per_round: episodes collected per round.
        updates_per_round: gradient updates per round.
        window: rounds per moving average of the plateau rule.
        tol: relative improvement below which the reward has plateaued.
        min_rounds: rounds before the rule may stop training.
        batch_size / buffer_size: replay minibatch and capacity (transitions).
        lr / adv_lr: critic and state-adversary learning rates (Adam); defaults are the paper's.
        tau: soft target update rate.
        hidden / depth: MLP sizes of the state adversaries and their critics (default: the run's).
        exploration: std of the state adversaries' exploration noise, fraction of ε.
    """

    max_episodes: int = 2000
    episodes_per_round: int = 10
    updates_per_round: int = 25
    window: int = 5
    tol: float = 0.02
    min_rounds: int = 10
    batch_size: int = 1024
    buffer_size: int = 100_000
    lr: float = 0.01
    adv_lr: float = 0.005
    tau: float = 0.01
    hidden: int | None = None
    depth: int | None = None
    exploration: float = 0.1

    def __post_init__(self) -> None:
        for name in ("max_episodes", "episodes_per_round", "updates_per_round", "window", "batch_size",
                     "buffer_size"):
            _check_pos_int(name, getattr(self, name))
        _check_pos_int("min_rounds", self.min_rounds, minimum=0)
        for name in ("lr", "adv_lr", "tau"):
            _check_pos_float(name, getattr(self, name))
        _check_pos_float("tol", self.tol, allow_zero=True)
        _check_pos_float("exploration", self.exploration, allow_zero=True)
        for name in ("hidden", "depth"):
            if getattr(self, name) is not None:
                _check_pos_int(name, getattr(self, name))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _plateaued(returns: list[float], opts: BestResponseOptions) -> bool:
    k = opts.window
    if len(returns) < max(opts.min_rounds, 2 * k):
        return False
    recent = sum(returns[-k:]) / k
    before = sum(returns[-2 * k:-k]) / k
    return (recent - before) / max(abs(before), 1.0) < opts.tol


def train_best_response(run, config, *, options: BestResponseOptions | None = None, seed: int = 0,
                        logger=None, on_round: Callable[[dict, int], None] | None = None
                        ) -> tuple[dict, dict[str, Any]]:
    """Trains fresh state adversaries (one per group, f1 within the run's ε-set) against the frozen agents.

    Args:
        run: a :class:`~torchrl_mgspa.evaluation.LoadedRun` (its actors are frozen and deterministic).
        config: the evaluation's TrainConfig (the run's, with the attack's ε).

    Keyword Args:
        options: :class:`BestResponseOptions` (budget, plateau rule).
        seed: seeds the adversaries' initialisation, the env and the exploration noise.
        logger: optional MCAP logger: one ``/attack/best_response`` record per round.
        on_round: called as ``on_round(adversaries, episodes)`` after each round's updates, e.g. to test
            the attack at several budgets in one run (a budget's training is a prefix of a larger one's:
            the options fix the schedule). It must leave the global RNG state as it found it, or the
            training that follows differs from a run without it.

    Returns:
        ``(adversaries, info)`` with ``info`` = episodes, rounds, stop reason ("plateau"/"budget"), the
        per-round return of all state adversaries together (``adversary_returns``, what the plateau rule
        reads) and per group (``group_returns``: ``{group: [return per round]}``).
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler
    from torchrl.objectives import SoftUpdate

    from torchrl_mgspa.modules.adversary import StateAdversary
    from torchrl_mgspa.modules.critics import CentralisedCritic
    from torchrl_mgspa.objectives import MADDPGLoss
    from torchrl_mgspa.training.build import build_env, build_psets

    opts = options or BestResponseOptions()
    # The best response acts with f1: s̃ = s + b, b ∈ B(ε). Its rounds collect episodes_per_round
    # episodes: on as many side-by-side envs as divide both that and the test's env count.
    cfg = config.replace(perturbation="linear", num_envs=math.gcd(config.num_envs, opts.episodes_per_round))
    specs = run.parts.specs
    torch.manual_seed(seed)
    psets = build_psets(cfg, specs)
    cells = [opts.hidden or cfg.hidden] * (opts.depth or cfg.depth)
    advs = {g: StateAdversary(psets[g], group=g, n_agents=s.n_agents, obs_dim=s.obs_dim, num_cells=cells,
                              exploration_sigma=opts.exploration * cfg.epsilon)
            for g, s in specs.items()}
    # The state adversaries' critics Q_ĩ(s, b): every group's true observation and every b.
    in_shapes = {**{(g, "true_observation"): (s.n_agents, s.obs_dim) for g, s in specs.items()},
                 **{(g, "perturbation"): (s.n_agents, s.obs_dim) for g, s in specs.items()}}
    critics = {g: CentralisedCritic(g, in_shapes, n_agents=s.n_agents, num_cells=cells) for g, s in specs.items()}
    # The state adversaries squash inside StateAdversary (no pre-squash output to penalise).
    loss = MADDPGLoss(advs, critics, actor_reg=0.0)
    loss.set_keys(observation="true_observation", action="perturbation", reward="attacker_reward")
    loss.make_value_estimator(gamma=cfg.gamma)
    critic_opt = torch.optim.Adam(loss.critic_parameters(), lr=opts.lr)
    adv_opt = torch.optim.Adam(loss.actor_parameters(), lr=opts.adv_lr)
    updater = SoftUpdate(loss, tau=opts.tau)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(opts.buffer_size), sampler=RandomSampler(),
                                    batch_size=opts.batch_size)
    env = build_env(cfg, psets=psets, adversaries=advs, attack="adversary", seed=seed)
    # The frozen agents: actors only (no exploration module), so RANDOM collection explores the
    # state adversaries and nothing else.
    agents = TensorDictSequential(*run.parts.actors.values())
    for p in agents.parameters():
        p.requires_grad_(False)
    groups = list(specs)
    frames_per_batch = cfg.max_steps * opts.episodes_per_round
    collector = Collector(env, agents, frames_per_batch=frames_per_batch, total_frames=-1,
                          reset_at_each_iter=True, exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    returns: list[float] = []
    group_returns: dict[str, list[float]] = {g: [] for g in groups}
    episodes = 0
    reason = "budget"
    try:
        for batch in collector:
            batch = batch.reshape(-1).exclude("collector")
            for g in groups:
                batch.set(("next", g, "attacker_reward"), -batch.get(("next", g, "reward")))
            if buffer.storage.initialized:
                buffer.extend(batch)
            else:
                # torchrl announces the storage's first allocation at INFO level, in colour, on stdout,
                # where it would break `mgspa eval --json`: keep that one line quiet.
                import logging

                tl = logging.getLogger("torchrl")
                level = tl.level
                tl.setLevel(logging.WARNING)
                try:
                    buffer.extend(batch)
                finally:
                    tl.setLevel(level)
            n_ep = max(1, batch.numel() // cfg.max_steps)
            episodes += n_ep
            # Each group's state adversaries earn minus that group's reward (its mean over agents, summed
            # over steps). Their sum drives the plateau rule; per group it is kept too, because in a team
            # game the teams' rewards partly cancel in the sum (pp's collisions do entirely).
            team = {g: batch.get(("next", g, "reward")).squeeze(-1).mean(-1).sum() for g in groups}
            for g in groups:
                group_returns[g].append(-float(team[g]) / n_ep)
            returns.append(-float(sum(team.values())) / n_ep)
            if len(buffer) >= opts.batch_size:
                with set_exploration_type(ExplorationType.DETERMINISTIC):
                    for _ in range(opts.updates_per_round):
                        sample = buffer.sample()
                        lv, _ = loss.loss_value(sample)
                        critic_opt.zero_grad(set_to_none=True)
                        lv.backward()
                        critic_opt.step()
                        la, _ = loss.loss_actor(sample)
                        adv_opt.zero_grad(set_to_none=True)
                        la.backward()
                        adv_opt.step()
                        updater.step()
            if logger is not None:
                logger.log_record("/attack/best_response", {"round": len(returns), "episodes": episodes,
                                                            "adversary_return": returns[-1]})
            if on_round is not None:
                on_round(advs, episodes)
            if episodes >= opts.max_episodes:
                break  # the budget is spent: "budget" even if the plateau rule would also stop here
            if _plateaued(returns, opts):
                reason = "plateau"
                break
    finally:
        collector.shutdown()
        env.close()
        for p in agents.parameters():
            p.requires_grad_(True)
    info = {"episodes": episodes, "rounds": len(returns), "stopped": reason, "adversary_returns": returns,
            "group_returns": group_returns,
            "options": opts.to_dict()}
    return advs, info


# ---------------------------------------------------------------------------------------------- env builder
def build_attack_env(run, config, attack: str, *, seed: int, options: Mapping[str, Any] | None = None,
                     logger=None):
    """The test env of a run under ``best-response``, ``critic`` or ``mad``; returns ``(env, info)``.

    Args:
        run: the :class:`~torchrl_mgspa.evaluation.LoadedRun` under test.
        config: its TrainConfig with the evaluation's ε and env count.
        attack: one of :data:`WORST_CASE_ATTACKS`.

    Keyword Args:
        seed: seeds the env and the attack.
        options: ``steps`` / ``step_size`` / ``random_start`` (critic, MAD) or the fields of
            :class:`BestResponseOptions` (best-response).
        logger: MCAP logger for the best response's training rounds.
    """
    from torchrl_mgspa.training.build import build_env, build_psets

    if attack not in WORST_CASE_ATTACKS:
        raise ValueError(f"attack must be one of {', '.join(WORST_CASE_ATTACKS)}; got {attack!r}")
    options = dict(options or {})
    if attack == "best-response":
        advs, info = train_best_response(run, config, options=BestResponseOptions(**options), seed=seed,
                                         logger=logger)
        psets = {g: a.pset for g, a in advs.items()}
        env = build_env(config.replace(perturbation="linear"), psets=psets, adversaries=advs, attack="adversary",
                        seed=seed)
        return env, {"best_response": info}
    if config.history > 1:
        raise ValueError(
            f"--attack {attack} runs PGD on the current observation and supports Markov policies only "
            f"(history=1); this run has history={config.history} (use --attack best-response)")
    allowed = {"steps", "step_size", "random_start"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(f"unknown options {unknown} for --attack {attack}; allowed: {sorted(allowed)}")
    psets = build_psets(config, run.parts.specs)
    env = build_env(config, psets=psets, attack="none", seed=seed)
    env.append_transform(GradientAttack(
        psets, run.parts.actors, objective=attack, loss=run.parts.loss,
        with_perturbation=config.algo == "rmaac", seed=seed, **options))
    return env, {"gradient_attack": {"steps": env.transform[-1].steps, "step_size": env.transform[-1].step_size}}
