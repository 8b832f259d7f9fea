"""Builds everything a training or evaluation run needs from a :class:`TrainConfig`.

Kept apart from the loop so that evaluation, the benchmarks and the tutorial reuse exactly the same
env / module / loss construction as ``mgspa train``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import unravel_key
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import SoftUpdate

from torchrl_mgspa.envs import make_env
from torchrl_mgspa.modules.actors import GroupSpec, group_specs, make_actors, make_collector_policy, make_exploration
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives.soft_update import FlatSoftUpdate
from torchrl_mgspa.perturbations import PerturbationSet
from torchrl_mgspa.training.aliases import AliasedEntries
from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.packed_storage import RowPackedTensorStorage
from torchrl_mgspa.transforms import StatePerturbation, history_transform

__all__ = ["Components", "build_components", "build_env", "build_psets", "m3ddpg_teams", "make_buffer", "make_collector",
           "stored_aliases"]


@dataclass
class Components:
    """The parts of a run. ``loss`` owns every trained parameter (actors, critics, state adversaries)."""

    env: EnvBase
    specs: dict[str, GroupSpec]
    psets: dict[str, PerturbationSet]
    actors: dict[str, TensorDictModuleBase]
    adversaries: dict[str, StateAdversary]
    exploration: dict[str, TensorDictModuleBase]
    policy: TensorDictModuleBase
    loss: Any
    optimizers: dict[str, torch.optim.Optimizer]
    updater: SoftUpdate


def build_psets(config: TrainConfig, specs: dict[str, GroupSpec]) -> dict[str, PerturbationSet]:
    return {
        g: PerturbationSet(config.epsilon, norm=config.norm, n_agents=s.n_agents, obs_dim=s.obs_dim)
        for g, s in specs.items()
    }


def build_env(
    config: TrainConfig,
    *,
    psets: dict[str, PerturbationSet] | None = None,
    adversaries: dict[str, StateAdversary] | None = None,
    attack: str = "adversary",
    sigma: float | None = None,
    seed: int | None = None,
) -> EnvBase:
    """The env of a run: backend env, then StatePerturbation, then (history > 1) CatFrames.

    Every run, also a clean MADDPG run, carries a StatePerturbation (``attack="none"`` when there is
    no state adversary) so that the tensordict layout of docs/design.md holds everywhere.
    """
    seed = config.seed if seed is None else seed
    base = make_env(
        config.scenario,
        backend=config.backend,
        num_envs=config.num_envs,
        seed=seed,
        max_steps=config.max_steps,
        device=config.device,
        # A batch of one copy rather than the bare PettingZooWrapper: one collection path for every
        # num_envs, and torchrl's wrapper bookkeeping per step costs more than the mpe2 step itself.
        batched=True,
        **config.scenario_kwargs,
    )
    if psets is None:
        psets = build_psets(config, group_specs(base))
    if adversaries and attack in ("adversary", "gaussian", "laplace"):
        # The adversaries carry their own sets (the transform refuses a second copy).
        perturb = StatePerturbation(adversaries=adversaries, attack=attack,
                                    format=config.perturbation if attack == "adversary" else "linear",
                                    sigma=config.sigma if sigma is None else sigma, seed=seed)
    else:
        perturb = StatePerturbation(psets, attack=attack, sigma=config.sigma if sigma is None else sigma, seed=seed)
    env = TransformedEnv(base, perturb, auto_unwrap=True)  # the default, said aloud: no "Nested TransformedEnvs" warning
    if config.history > 1:
        # History-dependent policies (paper, h = 4): the actors read the last h PERTURBED observations.
        env.append_transform(history_transform(list(psets), config.history))
    return env


def make_buffer(config: TrainConfig, *, aliases: dict | None = None) -> TensorDictReplayBuffer:
    """Uniform replay over a preallocated storage (LazyTensorStorage allocates its full capacity at
    the first write, so the memory is fixed from then on; prioritized replay does not load here),
    laid out with each transition's entries side by side (:class:`~torchrl_mgspa.training.packed_storage.RowPackedTensorStorage`).

    ``aliases`` (alias key -> source key, see :func:`stored_aliases`): entries stored once, as their
    source, and put back into every sample (:class:`~torchrl_mgspa.training.aliases.AliasedEntries`).
    """
    return TensorDictReplayBuffer(
        storage=RowPackedTensorStorage(config.buffer_size, device=config.device),
        sampler=RandomSampler(),
        batch_size=config.batch_size,
        transform=AliasedEntries(aliases) if aliases else None,
    )


def make_collector(env: EnvBase, policy: TensorDictModuleBase, *, frames_per_batch: int,
                   device: str | torch.device = "cpu") -> Collector:
    """The training collector: ``frames_per_batch`` frames per batch, every env reset at each batch
    (a batch is whole episodes), exploration on, endless (``total_frames=-1``; the caller stops).

    ``device`` is given explicitly: without it the collector's policy device is None against the
    env's "cpu" and the whole carrier is cast to cpu at every step (a copy of every entry).
    ``track_traj_ids=False``: nothing here reads ``("collector", "traj_ids")`` (a batch is whole
    episodes, rows are envs), so updating them at every step would be work for nothing.
    """
    return Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1, device=device,
                     reset_at_each_iter=True, exploration_type=ExplorationType.RANDOM,
                     auto_register_policy_transforms=False, track_traj_ids=False)


def stored_aliases(env: EnvBase, in_keys) -> dict:
    """``{(g, "true_observation"): (g, "observation")}``, and the same under ``"next"``, for every
    group whose observation the env's StatePerturbation does not perturb (``attack="none"``) and
    whose two entries are both among ``in_keys`` (what the loss reads): there the true observation
    is a copy of the observation, and the largest part of a transition is stored once, not twice.
    Empty when the env perturbs (``AliasedEntries`` would refuse the data anyway)."""
    transforms = getattr(env, "transform", None)
    found = [t for t in (transforms if isinstance(transforms, Compose) else [transforms])
             if isinstance(t, StatePerturbation)]
    if len(found) != 1 or found[0].attack != "none":
        return {}
    keys = {unravel_key(k) for k in in_keys}
    out = {}
    for g in found[0].groups:
        for prefix in ((), ("next",)):
            alias, source = (*prefix, g, "true_observation"), (*prefix, g, "observation")
            if alias in keys and source in keys:
                out[alias] = source
    return out


def build_components(config: TrainConfig, *, env: EnvBase | None = None) -> Components:
    """Env, actors, state adversaries, critics, loss, optimisers and target updater for ``config``."""
    torch.manual_seed(config.seed)
    base_specs = group_specs(make_env(config.scenario, backend=config.backend, num_envs=1,
                                      max_steps=config.max_steps, **config.scenario_kwargs))
    psets = build_psets(config, base_specs)
    cells = [config.hidden] * config.depth
    adversaries: dict[str, StateAdversary] = {}
    if config.has_state_adversaries:
        adversaries = {
            g: StateAdversary(psets[g], group=g, n_agents=s.n_agents, obs_dim=s.obs_dim, num_cells=cells,
                              share_params=config.share_params,
                              exploration_sigma=config.adversary_noise * config.epsilon, device=config.device)
            for g, s in base_specs.items()
        }
    if env is None:
        if adversaries:
            env = build_env(config, psets=psets, adversaries=adversaries, attack="adversary")
        elif config.observation_noise > 0:
            env = build_env(config, psets=psets, attack="fixed-gaussian", sigma=config.observation_noise)
        else:
            env = build_env(config, psets=psets, attack="none")
    # Actors read the perturbed observation (stacked for history policies); critics the true one.
    obs_key = "observation_history" if config.history > 1 else "observation"
    actor_specs = group_specs(env, obs_key=obs_key)
    actors = make_actors(actor_specs, num_cells=cells, obs_key=obs_key, share_params=config.share_params,
                         device=config.device)
    exploration = make_exploration(actor_specs, sigma_init=config.action_noise, device=config.device)
    policy = make_collector_policy(actors, exploration)
    # RMAAC's critics read every state adversary's b (the paper's q(s, a, b)) unless the run is the
    # q(s, a) ablation; TrainConfig refuses critic_perturbation=False for the baselines.
    critics = make_critics(base_specs, with_perturbation=config.algo == "rmaac" and config.critic_perturbation,
                           num_cells=cells, share_params=config.share_params, device=config.device)
    loss = _make_loss(config, actors, critics, adversaries, psets)
    loss.make_value_estimator(gamma=config.gamma)
    # fused=True: one kernel for all parameters instead of a Python loop over them (the same Adam
    # update; for these small networks the loop, not the arithmetic, is most of a step).
    fused = {"fused": True} if torch.device(config.device).type in ("cpu", "cuda") else {}
    optimizers = {
        "critic": torch.optim.Adam(list(loss.critic_parameters()), lr=config.lr, **fused),
        "actor": torch.optim.Adam(list(loss.actor_parameters()), lr=config.lr, **fused),
    }
    if adversaries:
        # "state_adversary", not "adversary": these keys name the update record's grad_norms and
        # learning_rates, beside per-group entries where "adversary" is MPE's own group (simple_tag's
        # predators, simple_push's pusher).
        optimizers["state_adversary"] = torch.optim.Adam(list(loss.adversary_parameters()), lr=config.adv_lr, **fused)
    updater = FlatSoftUpdate(loss, tau=config.tau)
    return Components(env=env, specs=base_specs, psets=psets, actors=actors, adversaries=adversaries,
                      exploration=exploration, policy=policy, loss=loss, optimizers=optimizers, updater=updater)


def m3ddpg_teams(groups: list[str]) -> dict[str, str]:
    """Which groups are teammates for M3DDPG's ε_team / ε_opp.

    In every MPE scenario the groups whose names contain ``"adversary"`` (MPE's adversary agents and
    simple_world_comm's leader) form one team and all other groups (``agent``, or the cooperative
    ``speaker`` and ``listener`` of nc) the other.
    """
    return {g: ("adversaries" if "adversary" in g else "good") for g in groups}


def _make_loss(config, actors, critics, adversaries, psets):
    import torchrl_mgspa.objectives as objectives

    if config.algo == "maddpg":
        return objectives.MADDPGLoss(actors, critics, actor_reg=config.actor_reg, other_actions=config.other_actions)
    if config.algo == "m3ddpg":
        return objectives.M3DDPGLoss(actors, critics, epsilon_opponent=config.eps_opp, epsilon_team=config.eps_team,
                                     teams=m3ddpg_teams(list(actors)), actor_reg=config.actor_reg)
    return objectives.RMAACLoss(actors, critics, adversaries, perturbation=config.perturbation, sigma=config.sigma,
                     reg=config.reg, actor_reg=config.actor_reg)
