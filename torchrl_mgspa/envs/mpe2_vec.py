"""``MPE2VecEnv``: ``num_envs`` copies of one mpe2 scenario stepped in one process, one TensorDict a step.

Written by hand because torchrl has no vectorised PettingZoo wrapper: the only batched path is a
:class:`~torchrl.envs.SerialEnv` of :class:`~torchrl.envs.libs.pettingzoo.PettingZooWrapper` s, and
on CN that wrapper bookkeeping costs several times the step mpe2 itself takes
(per-agent ``spec.encode`` and ``torch.tensor`` calls, a deepcopy of every observation dict for
action masks mpe2 does not have, one TensorDict per copy, then SerialEnv's buffer copies). Here the
copies' outputs are written into a few numpy arrays per step and wrapped once as tensors.

It is a drop-in for that path, checked entry by entry in tests/test_mpe2_vec.py:

* the same specs (built with the same torchrl conversion of the gymnasium spaces) and group map;
* the same seeding: copy ``i`` is reset once with ``seed + i`` when it is built (what
  PettingZooWrapper's construction does), later resets draw from each copy's own generator;
  :meth:`set_seed` chains the seeds as :meth:`SerialEnv.set_seed <torchrl.envs.SerialEnv.set_seed>`
  does (``seed``, ``seed_generator(seed)``, ...);
* partial resets through ``"_reset"`` and partial steps through ``"_step"`` touch only the masked
  copies, and what the other rows carry is what SerialEnv puts there.

A step drives each copy's raw mpe2 env (``SimpleEnv``, under PettingZoo's AEC-to-parallel, order
and clip wrappers) directly when that is provably the same computation (:func:`_direct_steppable`):
the wrapper chain spends about as long on its own bookkeeping (attribute forwarding through two
wrappers per lookup, a ``last()`` per agent that computes an observation it throws away, a Box
check per agent) as mpe2 spends on physics. What the chain does to the env's state is reproduced
in :meth:`MPE2VecEnv._direct_step`; a copy whose actions are not all inside their Box (clipped with
a warning by the chain, or refused when NaN) is stepped through the chain as before, and so are
resets and the end-of-episode cleanup of dead agents.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.libs.gym import _gym_to_torchrl_spec_transform, set_gym_backend
from torchrl.envs.utils import _aggregate_end_of_traj

__all__ = ["MPE2VecEnv"]


# mpe2 releases whose SimpleEnv.step the direct step reproduces, with the order in which the end of
# a cycle is decided: 1.1 checks the time limit first (truncation wins), 1.2 checks the scenario's
# success first (termination wins on the last cycle). Any other release steps through the chain
# (correct by construction, only slower) until its step has been compared here.
_SUCCESS_FIRST_BY_RELEASE = {(1, 1): False, (1, 2): True}


def _mpe2_release() -> tuple[int, int] | None:
    import mpe2

    try:
        major, minor = (int(x) for x in str(mpe2.__version__).split(".")[:2])
    except (AttributeError, ValueError):
        return None
    return major, minor


def _direct_steppable(par_env: Any) -> bool:
    """Whether one parallel step of ``par_env`` may be replaced by :meth:`MPE2VecEnv._direct_step`.

    True only for the exact chain mpe2's ``parallel_env`` builds for continuous actions,
    ``aec_to_parallel_wrapper(OrderEnforcingWrapper(ClipOutOfBoundsWrapper(SimpleEnv)))``, over a
    ``SimpleEnv`` whose ``step`` and reward bookkeeping are mpe2's / PettingZoo's own (a subclass may
    override ``_execute_world_step``, ``observe`` or the scenario: those are called, not copied),
    that does not render, and of an mpe2 release whose ``step`` the direct step was checked against
    (``_SUCCESS_FIRST_BY_RELEASE``).
    """
    if _mpe2_release() not in _SUCCESS_FIRST_BY_RELEASE:
        return False
    from gymnasium.spaces import Box
    from mpe2._mpe_utils.simple_env import SimpleEnv
    from pettingzoo.utils.conversions import aec_to_parallel_wrapper
    from pettingzoo.utils.env import AECEnv
    from pettingzoo.utils.wrappers import ClipOutOfBoundsWrapper, OrderEnforcingWrapper

    if type(par_env) is not aec_to_parallel_wrapper:
        return False
    order = par_env.aec_env
    if type(order) is not OrderEnforcingWrapper or type(order.env) is not ClipOutOfBoundsWrapper:
        return False
    raw = order.env.env
    cls = type(raw)
    return (isinstance(raw, SimpleEnv) and cls.step is SimpleEnv.step
            and cls._clear_rewards is AECEnv._clear_rewards and cls._accumulate_rewards is AECEnv._accumulate_rewards
            and raw.continuous_actions and raw.render_mode is None
            and all(type(raw.action_space(a)) is Box for a in raw.possible_agents))


def _pettingzoo_group_map(agent_names: list[str]) -> dict[str, list[str]]:
    # PettingZooWrapper._get_default_group_map for parallel envs, verbatim in effect: "name_<int>"
    # joins group "name", any other name is a group of its own.
    groups: dict[str, list[str]] = {}
    for name in agent_names:
        parts = name.split("_")
        try:
            int(parts[-1])
            follows = len(parts) > 1
        except ValueError:
            follows = False
        group = "_".join(parts[:-1]) if follows else name
        groups.setdefault(group, []).append(name)
    return groups


def _slice(arr: np.ndarray, sl: slice | None) -> torch.Tensor:
    # sl is None when one group holds every agent: the whole array, no copy.
    return torch.from_numpy(arr if sl is None else np.ascontiguousarray(arr[:, sl]))


def _bool_spec(shape: tuple[int, ...], device) -> Categorical:
    return Categorical(n=2, shape=torch.Size(shape), dtype=torch.bool, device=device)


class MPE2VecEnv(EnvBase):
    """``num_envs`` PettingZoo parallel envs of one mpe2 scenario with batch size ``(num_envs,)``.

    The layout is PettingZooWrapper's (``use_mask=False``, continuous actions), batched: per group
    ``g`` of ``n`` agents ``(g, "observation")`` ``(num_envs, n, obs_dim)``, ``(g, "action")``,
    ``("next", g, "reward")`` ``(num_envs, n, 1)``, ``(g, "done" | "terminated" | "truncated")``
    ``(num_envs, n, 1)``, and root flags ``(num_envs, 1)`` that are the any-reduction over all
    agents.

    Args:
        module: an mpe2 scenario module (``mpe2.simple_spread_v3``; ``_v4`` in mpe2 1.2) or its import path.

    Keyword Args:
        num_envs: the number of copies (>= 1).
        max_steps: episode length, mpe2's ``max_cycles``: the step that reaches it is ``truncated``
            (``terminated`` instead where the scenario succeeds on it under mpe2 1.2).
        seed: copy ``i`` is first reset with ``seed + i``; ``None``: unseeded.
        device: the device of the returned tensors (mpe2 itself runs in numpy).
        **scenario_kwargs: keywords of the module's ``parallel_env`` (e.g. ``N=4``).

    Examples:
        >>> from torchrl_mgspa.envs import SCENARIOS
        >>> env = MPE2VecEnv(SCENARIOS["cn"].mpe2_module_path, num_envs=4, seed=0)  # mpe2.simple_spread_v*
        >>> env.group_map
        {'agent': ['agent_0', 'agent_1', 'agent_2']}
        >>> env.rollout(25, break_when_any_done=False)["next", "agent", "reward"].shape
        torch.Size([4, 25, 3, 1])
    """

    def __init__(
        self,
        module: ModuleType | str,
        *,
        num_envs: int,
        max_steps: int = 25,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        **scenario_kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if isinstance(module, str):
            module = importlib.import_module(module)
        super().__init__(device=device, batch_size=torch.Size([num_envs]), allow_done_after_reset=True)
        self.num_envs = num_envs
        self.seed = seed
        self._envs = [module.parallel_env(continuous_actions=True, max_cycles=max_steps, **scenario_kwargs)
                      for _ in range(num_envs)]
        for i, env in enumerate(self._envs):
            env.reset(seed=None if seed is None else seed + i)
        first = self._envs[0]
        self.possible_agents = list(first.possible_agents)
        self.group_map = _pettingzoo_group_map(self.possible_agents)
        self._make_specs(first)
        self._make_layout()
        self._raws = [env.unwrapped for env in self._envs]
        self._direct = all(_direct_steppable(env) for env in self._envs)
        self._success_first = _SUCCESS_FIRST_BY_RELEASE.get(_mpe2_release(), False)
        if self._direct:
            self._make_direct_layout(first.unwrapped)

    # ------------------------------------------------------------------ specs and layout
    @set_gym_backend("gymnasium")
    def _make_specs(self, env) -> None:
        # As PettingZooWrapper._make_specs / _make_group_specs (use_mask=False), then batched as
        # SerialEnv batches its sub-env's specs.
        dev = self.device
        action_spec, observation_spec, reward_spec = Composite(), Composite(), Composite()
        done_spec = Composite({k: _bool_spec((1,), dev) for k in ("done", "terminated", "truncated")})
        for group, agents in self.group_map.items():
            n = len(agents)
            action_spec[group] = torch.stack([
                Composite({"action": _gym_to_torchrl_spec_transform(
                    env.action_space(a), remap_state_to_observation=False, categorical_action_encoding=False,
                    device=dev)}) for a in agents], dim=0)
            obs = torch.stack([
                Composite({"observation": _gym_to_torchrl_spec_transform(
                    env.observation_space(a), remap_state_to_observation=False, device=dev)}) for a in agents],
                dim=0)
            if isinstance(obs["observation"], Composite):
                raise ValueError(f"{type(env.unwrapped).__module__}: dict observations (action masks) are not "
                                 f"supported by MPE2VecEnv; use make_env(..., vectorized=False)")
            observation_spec[group] = obs
            reward_spec[group] = Composite(
                {"reward": Unbounded(shape=torch.Size((n, 1)), device=dev, dtype=torch.float32)},
                shape=torch.Size((n,)))
            done_spec[group] = Composite({k: _bool_spec((n, 1), dev) for k in ("done", "terminated", "truncated")},
                                         shape=torch.Size((n,)))
        b = self.num_envs
        self.action_spec = action_spec.expand(b)
        self.observation_spec = observation_spec.expand(b)
        self.reward_spec = reward_spec.expand(b)
        self.done_spec = done_spec.expand(b)

    def _make_layout(self) -> None:
        # Everything the hot path looks up, computed once.
        self._groups = [(g, names, len(names), int(self.observation_spec[g, "observation"].shape[-1]))
                        for g, names in self.group_map.items()]
        self._action_keys = [(g, "action") for g in self.group_map]
        self._agent_slots = [(k, j, name) for k, (g, names, _, _) in enumerate(self._groups)
                             for j, name in enumerate(names)]
        self._agent_names = [name for _, _, name in self._agent_slots]
        bounds = np.cumsum([0] + [n for _, _, n, _ in self._groups])
        self._group_slices = ([None] if len(self._groups) == 1 else
                              [slice(int(a), int(z)) for a, z in zip(bounds[:-1], bounds[1:])])
        self._group_bs = [torch.Size((self.num_envs, n)) for _, _, n, _ in self._groups]
        for g in self.group_map:
            # the numpy buffers below are float32, as every mpe2 observation space is
            dtype = self.observation_spec[g, "observation"].dtype
            if dtype != torch.float32:
                raise ValueError(f"MPE2VecEnv needs float32 observations; group {g!r} has {dtype}")
        # Observations of each copy's last reset: what SerialEnv's buffers hold for the rows a
        # partial reset leaves alone.
        self._reset_obs = [np.zeros((self.num_envs, n, d), np.float32) for _, _, n, d in self._groups]

    def _make_direct_layout(self, raw) -> None:
        # What _direct_step and its Box check need: each agent's slot in raw.current_actions (mpe2's
        # world order) and in our arrays, the agents in the order the wrapper observes them, and
        # per group the Box bounds as arrays (n, act_dim) to check all copies at once.
        slot_of = {name: (k, j) for k, j, name in self._agent_slots}
        self._world_slots = [(raw._index_map[name], *slot_of[name]) for name in self.possible_agents]
        self._obs_slots = [(name, *slot_of[name]) for name in self.possible_agents]
        self._boxes = []
        for (_, names, n, _), key in zip(self._groups, self._action_keys):
            spaces = [raw.action_space(a) for a in names]
            dtypes = {sp.dtype for sp in spaces}
            if len(dtypes) != 1:
                self._direct = False
                return
            shape = (self.num_envs, n, *spaces[0].shape)
            self._boxes.append((dtypes.pop(), shape, np.stack([sp.low for sp in spaces]),
                                np.stack([sp.high for sp in spaces])))

    def _inside_boxes(self, actions: list[np.ndarray]) -> np.ndarray | None:
        """Per copy: every agent's action passes ``Box.contains`` (as the clip wrapper checks it).

        ``None`` when no copy may be stepped directly.
        """
        if not self._direct:
            return None
        ok = np.ones(self.num_envs, dtype=bool)
        for a, (dtype, shape, low, high) in zip(actions, self._boxes):
            if a.shape != shape or not np.can_cast(a.dtype, dtype):
                return None
            ok &= ((a >= low) & (a <= high)).reshape(self.num_envs, -1).all(1)
        return ok

    # ------------------------------------------------------------------ the numpy generators
    def np_random_generators(self) -> list[np.random.Generator]:
        """Each copy's numpy Generator (mpe2 draws every reset from it), in copy order.

        A seeded reset replaces a copy's Generator: read them again after :meth:`set_seed`.
        """
        return [env.unwrapped.np_random for env in self._envs]

    # ------------------------------------------------------------------ seeding
    def _seed_copies(self, seed: int | None, static_seed: bool) -> int | None:
        # SerialEnv.set_seed: sub-env i gets the seed its predecessor's set_seed returned; each
        # PettingZooWrapper.set_seed is a reset(seed=...).
        for env in self._envs:
            env.reset(seed=seed)
            if seed is not None and not static_seed:
                seed = seed_generator(seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.seed = seed
        self._seed_copies(seed, False)

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Reseeds copy ``i`` with the ``i``-th seed of torchrl's chain from ``seed`` (as SerialEnv does).

        Returns:
            the next seed of the chain, for another env built beside this one.
        """
        self.seed = seed
        return self._seed_copies(seed, static_seed)

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        b = self.num_envs
        if tensordict is None:
            rows = range(b)
        else:
            # SerialEnv._reset's rule: the root "_reset" if present, else all reset keys together.
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset")
            else:
                mask = _aggregate_end_of_traj(tensordict, reset_keys=self.reset_keys)
            if mask.ndim > 1:
                mask = mask.reshape(b, -1).any(-1)
            elif not mask.ndim:
                mask = mask.expand(b)
            rows = mask.nonzero().flatten().tolist()
        obs = self._reset_obs
        for i in rows:
            observations, _ = self._envs[i].reset(**kwargs)
            for k, j, name in self._agent_slots:
                obs[k][i, j] = observations[name]
        out: dict[str, Any] = {}
        for (g, _, n, _), bs, o in zip(self._groups, self._group_bs, obs):
            out[g] = TensorDict._new_unsafe(
                {"observation": torch.from_numpy(o.copy()),
                 "done": torch.zeros((b, n, 1), dtype=torch.bool),
                 "terminated": torch.zeros((b, n, 1), dtype=torch.bool),
                 "truncated": torch.zeros((b, n, 1), dtype=torch.bool)},
                batch_size=bs, device=self._td_device)
        for k in ("done", "terminated", "truncated"):
            out[k] = torch.zeros((b, 1), dtype=torch.bool)
        return self._finish(TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self._td_device))

    @property
    def _td_device(self) -> torch.device | None:
        # numpy arrays become CPU tensors without a copy; for another device the TensorDict is built
        # device-less and moved once (_finish). A property, so that env.to(device) is followed.
        dev = self.device
        return dev if dev is None or dev.type == "cpu" else None

    def _finish(self, td: TensorDictBase) -> TensorDictBase:
        dev = self.device
        return td if dev is None or dev.type == "cpu" else td.to(dev)

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = self.num_envs
        partial = tensordict.get("_step", None)
        if partial is not None and bool(partial.all()):
            partial = None
        rows = range(b) if partial is None else partial.reshape(b).nonzero().flatten().tolist()
        actions = [tensordict.get(key).detach().cpu().numpy() for key in self._action_keys]
        groups, slots, names = self._groups, self._agent_slots, self._agent_names
        n_all = len(names)
        obs = [np.zeros((b, n, d), np.float32) for _, _, n, d in groups]
        # Rewards and flags of all copies and agents in one flat list each: one numpy conversion a
        # step instead of one small write per agent.
        rew = [0.0] * (b * n_all)
        term = [False] * (b * n_all)
        trunc = [False] * (b * n_all)
        direct = self._inside_boxes(actions)
        for i in rows:
            if direct is not None and direct[i]:
                self._direct_step(i, actions, obs, rew, term, trunc)
                continue
            observations, rewards, terminations, truncations, _ = self._envs[i].step(
                {name: actions[k][i, j] for k, j, name in slots})
            if len(observations) != n_all:
                self._raise_no_live_agents(i)
            for k, j, name in slots:
                obs[k][i, j] = observations[name]
            at = i * n_all
            rew[at:at + n_all] = [rewards[name] for name in names]
            term[at:at + n_all] = [terminations[name] for name in names]
            trunc[at:at + n_all] = [truncations[name] for name in names]
        rew_a = np.array(rew, np.float32).reshape(b, n_all, 1)
        term_a = np.array(term, np.bool_).reshape(b, n_all, 1)
        trunc_a = np.array(trunc, np.bool_).reshape(b, n_all, 1)
        done_a = term_a | trunc_a
        out: dict[str, Any] = {}
        for (g, _, _, _), bs, sl, o in zip(groups, self._group_bs, self._group_slices, obs):
            out[g] = TensorDict._new_unsafe(
                {"observation": torch.from_numpy(o), "reward": _slice(rew_a, sl), "done": _slice(done_a, sl),
                 "terminated": _slice(term_a, sl), "truncated": _slice(trunc_a, sl)},
                batch_size=bs, device=self._td_device)
        # PettingZooWrapper's root flags (done_on_any for parallel envs): any agent of any group
        out["done"] = torch.from_numpy(done_a.any(1))
        out["terminated"] = torch.from_numpy(term_a.any(1))
        out["truncated"] = torch.from_numpy(trunc_a.any(1))
        result = self._finish(TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self._td_device))
        if partial is not None:
            # SerialEnv's placeholder for the rows not stepped: the input's observation and done
            # flags, zero reward.
            keep = ~partial.reshape(b)
            for key in self._carried_keys:
                prev = tensordict.get(key, None)
                if prev is not None:
                    result.get(key)[keep] = prev[keep].to(self.device)
        return result

    def _raise_no_live_agents(self, i: int) -> None:
        # PettingZooWrapper(use_mask=False) refuses this too: a copy stepped past its end.
        raise ValueError(f"copy {i} of {type(self._raws[i]).__module__} has no live agents "
                         f"(stepped after its episode ended without a reset)")

    def _direct_step(self, i: int, actions: list[np.ndarray], obs: list[np.ndarray], rew: list, term: list,
                     trunc: list) -> None:
        """One parallel step of copy ``i`` on its raw ``SimpleEnv``, as the wrapper chain would do it.

        The chain's ``step`` feeds the agents' actions one by one to ``SimpleEnv.step``, which stores
        each in ``current_actions``, advances the agent selector (a full cycle leaves it where it
        was), clears the rewards after every agent but the last and, after the last, runs
        ``_execute_world_step``, counts the step and sets truncations (``steps >= max_cycles``) or
        terminations (``scenario.is_terminal``), in the installed release's order. Each agent's ``_cumulative_rewards`` ends the cycle
        at ``0 + reward`` and the chain reports rewards summed onto an int 0 (``defaultdict(int)``),
        so ``+ 0`` here too (it turns a -0.0 into 0.0 as the chain does). The actions reach mpe2 as
        the same numpy views; the caller has checked they are inside their Box, so the clip wrapper
        would pass them unchanged. The observations ``last()`` computes before each agent's action
        are discarded by the chain and not computed (mpe2's observations are pure functions of the
        world). Dead agents are then removed through the chain itself, exactly as it does.
        """
        raw = self._raws[i]
        if not raw.agents:
            self._raise_no_live_agents(i)
        current = raw.current_actions
        for w, k, j in self._world_slots:
            current[w] = actions[k][i, j]
        raw._execute_world_step()
        raw.steps += 1
        if self._success_first:
            if raw.scenario.is_terminal(raw.world):
                for a in raw.agents:
                    raw.terminations[a] = True
            elif raw.steps >= raw.max_cycles:
                for a in raw.agents:
                    raw.truncations[a] = True
        elif raw.steps >= raw.max_cycles:
            for a in raw.agents:
                raw.truncations[a] = True
        elif raw.scenario.is_terminal(raw.world):
            for a in raw.agents:
                raw.terminations[a] = True
        rewards, cumulative = raw.rewards, raw._cumulative_rewards
        for a in raw.agents:
            cumulative[a] = 0 + rewards[a]
        names = self._agent_names
        n_all = len(names)
        at = i * n_all
        rew[at:at + n_all] = [rewards[name] + 0 for name in names]
        terminations, truncations = raw.terminations, raw.truncations
        ends = [terminations[name] for name in names]
        cuts = [truncations[name] for name in names]
        term[at:at + n_all] = ends
        trunc[at:at + n_all] = cuts
        observe = raw.observe
        for name, k, j in self._obs_slots:
            obs[k][i, j] = observe(name)
        par = self._envs[i]
        order = par.aec_env
        order._has_updated = True
        if any(ends) or any(cuts):
            while raw.agents and (raw.terminations[raw.agent_selection] or raw.truncations[raw.agent_selection]):
                order.step(None)
        # the chain sets par.agents = aec_env.agents, which its attribute forwarding resolves to raw.agents
        par.agents = raw.agents

    @property
    def _carried_keys(self) -> list:
        keys = [(g, k) for g in self.group_map for k in ("observation", "done", "terminated", "truncated")]
        return keys + ["done", "terminated", "truncated"]

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.__dict__.get("_envs", []):
            env.close()
        self.is_closed = True

    def __repr__(self) -> str:
        name = type(self._envs[0].unwrapped).__module__.rpartition(".")[0] if self.__dict__.get("_envs") else "?"
        return f"{type(self).__name__}({name}, num_envs={self.num_envs}, groups={list(self.group_map)})"
