"""Each loss learns: a plain torchrl loop (Collector, replay buffer, loss, Adam, SoftUpdate) improves the
deterministic episode reward of a small two-group navigation game clearly over its untrained start.

The game is written here as a vectorised torchrl env because mpe2 through PettingZooWrapper runs at
about 0.8k steps/s on this machine kind, too slow for a test-sized budget. It has the features the
losses must handle: two groups with different observation sizes, per-agent rewards, done flags only
at the root (as VMAS), and episodes that end by truncation (the targets must bootstrap there).
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from torchrl_mgspa.modules.actors import make_actors, make_collector_policy, make_exploration
from torchrl_mgspa.modules.adversary import StateAdversary
from torchrl_mgspa.modules.critics import make_critics
from torchrl_mgspa.objectives import M3DDPGLoss, MADDPGLoss, RMAACLoss
from torchrl_mgspa.perturbations import PerturbationSet
from torchrl_mgspa.transforms import StatePerturbation

GROUPS = {"agent": (2, 4), "scout": (1, 6)}  # group -> (n_agents, obs_dim)
STEP = 0.25


class PointNav(EnvBase):
    """Every agent moves a point by ``STEP · a`` (a ∈ [-1, 1]²) and is rewarded −‖position − its own target‖.

    Observations: agents ``[target − pos, pos]`` (4), the scout ``[target − pos, pos, t / T, 1]`` (6).
    """

    def __init__(self, num_envs: int, *, max_steps: int = 8, seed: int = 0):
        super().__init__(batch_size=[num_envs])
        self.max_steps = max_steps
        self.group_map = {g: [f"{g}_{i}" for i in range(n)] for g, (n, _) in GROUPS.items()}
        N = num_envs
        self.observation_spec = Composite(
            {g: Composite({"observation": Unbounded((N, n, d))}, shape=(N, n)) for g, (n, d) in GROUPS.items()},
            shape=(N,),
        )
        self.action_spec = Composite(
            {g: Composite({"action": Bounded(-1.0, 1.0, (N, n, 2))}, shape=(N, n)) for g, (n, _) in GROUPS.items()},
            shape=(N,),
        )
        self.reward_spec = Composite(
            {g: Composite({"reward": Unbounded((N, n, 1))}, shape=(N, n)) for g, (n, _) in GROUPS.items()},
            shape=(N,),
        )
        self.done_spec = Composite(
            {k: Categorical(2, (N, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")}, shape=(N,)
        )
        self._gen = torch.Generator().manual_seed(seed)
        self.pos = {g: torch.zeros(N, n, 2) for g, (n, _) in GROUPS.items()}
        self.target = {g: torch.zeros(N, n, 2) for g, (n, _) in GROUPS.items()}
        self.t = torch.zeros(N, 1)

    def _set_seed(self, seed):
        self._gen.manual_seed(int(seed) if seed is not None else 0)

    def _obs(self) -> dict:
        out = {}
        for g in GROUPS:
            feats = [self.target[g] - self.pos[g], self.pos[g]]
            if g == "scout":
                n = self.pos[g].shape[1]
                feats += [(self.t / self.max_steps).unsqueeze(1).expand(-1, n, 1), torch.ones(self.t.shape[0], n, 1)]
            out[g] = TensorDict({"observation": torch.cat(feats, -1)}, batch_size=self.pos[g].shape[:2])
        return out

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        N = self.batch_size[0]
        mask = torch.ones(N, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(N)
        for g, (n, _) in GROUPS.items():
            self.pos[g][mask] = torch.rand(int(mask.sum()), n, 2, generator=self._gen) * 2 - 1
            self.target[g][mask] = torch.rand(int(mask.sum()), n, 2, generator=self._gen) * 2 - 1
        self.t[mask] = 0
        flags = torch.zeros(N, 1, dtype=torch.bool)
        return TensorDict({**self._obs(), "done": flags, "terminated": flags.clone(), "truncated": flags.clone()}, [N])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        N = self.batch_size[0]
        out = {}
        for g in GROUPS:
            a = tensordict.get((g, "action")).clamp(-1, 1)
            self.pos[g] = (self.pos[g] + STEP * a).clamp(-2, 2)
        self.t = self.t + 1
        obs = self._obs()
        for g in GROUPS:
            obs[g].set("reward", -(self.pos[g] - self.target[g]).norm(dim=-1, keepdim=True))
            out[g] = obs[g]
        truncated = self.t >= self.max_steps
        return TensorDict(
            {**out, "done": truncated.clone(), "terminated": torch.zeros(N, 1, dtype=torch.bool), "truncated": truncated},
            [N],
        )


def _episode_reward(env: EnvBase, policy, episodes_env: EnvBase | None = None) -> float:
    """Mean over envs and agents of the summed reward of one deterministic episode."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(env.max_steps if hasattr(env, "max_steps") else env.base_env.max_steps, policy, break_when_any_done=False)
    per_agent = torch.cat([td["next", g, "reward"].sum(1).reshape(-1) for g in GROUPS])
    return float(per_agent.mean())


class _Still(torch.nn.Module):
    """The do-nothing policy: the reference a non-learning loss cannot beat."""

    def forward(self, td):
        for g, (n, _) in GROUPS.items():
            td.set((g, "action"), torch.zeros(*td.batch_size, n, 2))
        return td


def _train(algo: str, *, seed: int = 0, budget_batches: int = 22) -> tuple[float, float, float]:
    torch.manual_seed(seed)
    base = PointNav(32, seed=seed)
    eval_base = PointNav(128, seed=seed + 1000)
    actors = make_actors(base, num_cells=(32, 32))
    if algo == "rmaac":
        advs = {
            g: StateAdversary(PerturbationSet(0.1), group=g, n_agents=n, obs_dim=d, num_cells=(32, 32), exploration_sigma=0.05)
            for g, (n, d) in GROUPS.items()
        }
        env = TransformedEnv(base, StatePerturbation(adversaries=advs, seed=seed))
        critics = make_critics(base, with_perturbation=True, num_cells=(32, 32))
        loss = RMAACLoss(actors, critics, advs)
    else:
        env = base
        critics = make_critics(base, state_key="observation", num_cells=(32, 32))
        loss = MADDPGLoss(actors, critics) if algo == "maddpg" else M3DDPGLoss(actors, critics)
    loss.make_value_estimator(gamma=0.9)
    eval_policy = make_collector_policy(actors)
    still = _episode_reward(eval_base, _Still())
    before = _episode_reward(eval_base, eval_policy)

    policy = make_collector_policy(actors, make_exploration(base, sigma_init=0.3))
    frames = base.batch_size[0] * base.max_steps
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * budget_batches)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(frames * budget_batches), batch_size=256)
    updater = SoftUpdate(loss, tau=0.05)
    critic_opt = torch.optim.Adam(loss.critic_parameters(), lr=3e-3)
    actor_opt = torch.optim.Adam(loss.actor_parameters(), lr=3e-3)
    adv_opt = torch.optim.Adam(loss.adversary_parameters(), lr=1.5e-3) if algo == "rmaac" else None
    for i, batch in enumerate(collector):
        rb.extend(batch.reshape(-1))
        if i < 2:  # warm-up: a few episodes of exploration before the first update
            continue
        for _ in range(8):
            sample = rb.sample()
            lv, _ = loss.loss_value(sample)
            critic_opt.zero_grad()
            lv.backward()
            critic_opt.step()
            la, _ = loss.loss_actor(sample)
            actor_opt.zero_grad()
            la.backward()
            actor_opt.step()
            if adv_opt is not None:
                lb, _ = loss.loss_adversary(sample)
                adv_opt.zero_grad()
                lb.backward()
                adv_opt.step()
            updater.step()
    collector.shutdown()
    after = _episode_reward(eval_base, eval_policy)
    return still, before, after


@pytest.mark.parametrize("algo", ["maddpg", "m3ddpg", "rmaac"])
def test_loss_learns_point_navigation(algo):
    still, before, after = _train(algo)
    # Rewards are negative distances: the trained agents must close clearly more than a third of the
    # distance that standing still leaves, and beat their own untrained start by the same margin.
    assert after > still + 0.35 * abs(still), (algo, still, before, after)
    assert after > before + 0.35 * abs(still), (algo, still, before, after)
