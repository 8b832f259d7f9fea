"""Finite MG-SPAs (Markov games with state-perturbation adversaries) defined from arrays.

A :class:`TabularMGSPA` holds the model of the paper's Definition (section "Markov Game with State
Perturbation Adversaries"): true states ``S``, agents ``i`` with action sets ``A^i``, one *state
adversary* ``ĩ`` per agent with action set ``B^ĩ``, rewards ``r^i(s, a, b)``, transitions
``p(s' | s, a, b)``, the perturbation map ``f(s, b^ĩ) = s̃^i`` (agent ``i`` observes a state index)
and the constraint set (which ``b^ĩ`` keep ``s̃^i`` inside the ε-ball ``B(ε, s)``).

Joint actions are flattened in C order: ``a = (a^1, ..., a^N)`` has index
``np.ravel_multi_index(a, action_sizes)``; the same for ``b``. Arrays are stored flattened:
``reward[i, s, a, b]`` and ``transition[s, a, b, s']``.

:func:`two_player_game` is the paper's two-player game (appendix "Two-player game") and
:class:`TabularMGSPAEnv` a torchrl :class:`~torchrl.envs.EnvBase` over any finite MG-SPA.

Names: the paper's *state adversaries* (key ``"perturbation"``) are not MPE's "adversary" agents.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

__all__ = ["TabularMGSPA", "two_player_game", "TabularMGSPAEnv"]


def _as_int_tuple(name: str, values: Sequence[int]) -> tuple[int, ...]:
    out = tuple(int(v) for v in values)
    if not out or any(v < 1 for v in out):
        raise ValueError(f"{name} must be a non-empty sequence of positive integers, got {values!r}")
    return out


@dataclass(frozen=True, eq=False)
class TabularMGSPA:
    """A finite MG-SPA, validated on construction.

    Args:
        reward: ``r^i(s, a, b)``, shape ``(N, S, *action_sizes, *perturbation_sizes)`` or already
            flattened ``(N, S, |A|, |B|)``.
        transition: ``p(s' | s, a, b)``, shape ``(S, *action_sizes, *perturbation_sizes, S)`` or
            ``(S, |A|, |B|, S)``; must sum to one over ``s'``.
        perturbation: ``f(s, b^ĩ)`` per adversary: a sequence of ``N`` integer arrays of shape
            ``(S, |B^ĩ|)`` holding the observed state index. ``f(s, ·)`` must be injective
            (the paper's Assumption 1-(4): a bijection onto its image).
        allowed: the constraint set, a sequence of ``N`` boolean arrays ``(S, |B^ĩ|)``: ``b^ĩ`` is
            allowed in ``s`` iff ``f(s, b^ĩ) ∈ B(ε, s)``. Default: every ``b`` allowed. At least one
            ``b`` must be allowed in every state.
        action_sizes: ``(|A^1|, ..., |A^N|)``.
        perturbation_sizes: ``(|B^1̃|, ..., |B^Ñ|)``.
        gamma: discount factor in ``[0, 1)``.
        initial: initial state distribution (default uniform).
        state_names: optional labels (e.g. ``("s0", "s1")``).

    Raises:
        ValueError: on shapes that disagree, probabilities that do not sum to one, negative
            probabilities, a non-injective ``f(s, ·)``, observed indices outside ``S`` or a state in
            which no perturbation is allowed.

    Examples:
        >>> game = two_player_game()
        >>> game.num_agents, game.num_states, game.num_joint_actions, game.num_joint_perturbations
        (2, 2, 4, 4)
    """

    reward: np.ndarray
    transition: np.ndarray
    perturbation: tuple
    action_sizes: tuple
    perturbation_sizes: tuple
    allowed: tuple | None = None
    gamma: float = 0.99
    initial: np.ndarray | None = None
    state_names: tuple | None = None
    # derived
    joint_action_index: np.ndarray = field(init=False, repr=False)
    joint_perturbation_index: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        a_sizes = _as_int_tuple("action_sizes", self.action_sizes)
        b_sizes = _as_int_tuple("perturbation_sizes", self.perturbation_sizes)
        n = len(a_sizes)
        if len(b_sizes) != n:
            raise ValueError(
                f"perturbation_sizes has {len(b_sizes)} entries but action_sizes has {n}: "
                "every agent needs exactly one state adversary"
            )
        if not (0.0 <= float(self.gamma) < 1.0):
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma!r}")
        n_a, n_b = int(np.prod(a_sizes)), int(np.prod(b_sizes))
        r = np.asarray(self.reward, dtype=float)
        if r.ndim >= 2:
            n_s = r.shape[1]
        else:
            raise ValueError(f"reward must have shape (N, S, *action_sizes, *perturbation_sizes), got {r.shape}")
        if r.shape in ((n, n_s, *a_sizes, *b_sizes), (n, n_s, n_a, n_b)):
            r = r.reshape(n, n_s, n_a, n_b)
        else:
            raise ValueError(
                f"reward must have shape {(n, n_s, *a_sizes, *b_sizes)} or {(n, n_s, n_a, n_b)}, got {r.shape}"
            )
        if not np.all(np.isfinite(r)):
            raise ValueError("reward must be finite (the paper's Assumption 1-(1): bounded rewards)")
        p = np.asarray(self.transition, dtype=float)
        if p.shape in ((n_s, *a_sizes, *b_sizes, n_s), (n_s, n_a, n_b, n_s)):
            p = p.reshape(n_s, n_a, n_b, n_s)
        else:
            raise ValueError(
                f"transition must have shape {(n_s, *a_sizes, *b_sizes, n_s)} or {(n_s, n_a, n_b, n_s)}, got {p.shape}"
            )
        if np.any(p < -1e-12):
            raise ValueError("transition has negative probabilities")
        bad = np.abs(p.sum(-1) - 1.0) > 1e-8
        if bad.any():
            s, a, b = (int(x) for x in np.argwhere(bad)[0])
            raise ValueError(
                f"transition[s={s}, a={a}, b={b}, :] sums to {p[s, a, b].sum():.6g}, not 1: "
                "p(.|s, a, b) must be a probability distribution"
            )
        if len(self.perturbation) != n:
            raise ValueError(f"perturbation must hold one (S, |B^i|) array per agent ({n}), got {len(self.perturbation)}")
        fs, allowed = [], []
        for i, (f_i, nb) in enumerate(zip(self.perturbation, b_sizes)):
            f_i = np.asarray(f_i)
            if f_i.shape != (n_s, nb) or not np.issubdtype(f_i.dtype, np.integer):
                raise ValueError(f"perturbation[{i}] must be an integer array of shape {(n_s, nb)}, got {f_i.dtype} {f_i.shape}")
            if f_i.min() < 0 or f_i.max() >= n_s:
                raise ValueError(f"perturbation[{i}] holds observed-state indices outside [0, {n_s})")
            for s in range(n_s):
                if len(set(f_i[s].tolist())) != nb:
                    raise ValueError(
                        f"perturbation[{i}][s={s}] = {f_i[s].tolist()} is not injective: f(s, .) must be a "
                        "bijection onto its image (the paper's Assumption 1-(4))"
                    )
            fs.append(f_i.astype(np.int64))
        if self.allowed is None:
            allowed = [np.ones((n_s, nb), dtype=bool) for nb in b_sizes]
        else:
            if len(self.allowed) != n:
                raise ValueError(f"allowed must hold one (S, |B^i|) boolean array per agent ({n})")
            for i, (m, nb) in enumerate(zip(self.allowed, b_sizes)):
                m = np.asarray(m, dtype=bool)
                if m.shape != (n_s, nb):
                    raise ValueError(f"allowed[{i}] must have shape {(n_s, nb)}, got {m.shape}")
                if not m.any(axis=1).all():
                    s = int(np.argwhere(~m.any(axis=1))[0, 0])
                    raise ValueError(f"allowed[{i}] allows no perturbation in state {s}: allow at least b with f(s, b) = s")
                allowed.append(m)
        if self.initial is None:
            init = np.full(n_s, 1.0 / n_s)
        else:
            init = np.asarray(self.initial, dtype=float)
            if init.shape != (n_s,) or np.any(init < 0) or abs(init.sum() - 1) > 1e-8:
                raise ValueError(f"initial must be a probability vector of length {n_s}")
        if self.state_names is not None and len(self.state_names) != n_s:
            raise ValueError(f"state_names must have {n_s} entries")
        set_(self, "reward", r)
        set_(self, "transition", p)
        set_(self, "perturbation", tuple(fs))
        set_(self, "allowed", tuple(allowed))
        set_(self, "action_sizes", a_sizes)
        set_(self, "perturbation_sizes", b_sizes)
        set_(self, "gamma", float(self.gamma))
        set_(self, "initial", init)
        # (|A|, N) and (|B|, N): per-agent components of every joint index
        set_(self, "joint_action_index", np.stack(np.unravel_index(np.arange(n_a), a_sizes), axis=1))
        set_(self, "joint_perturbation_index", np.stack(np.unravel_index(np.arange(n_b), b_sizes), axis=1))

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def num_agents(self) -> int:
        return len(self.action_sizes)

    @property
    def num_states(self) -> int:
        return self.reward.shape[1]

    @property
    def num_joint_actions(self) -> int:
        return self.reward.shape[2]

    @property
    def num_joint_perturbations(self) -> int:
        return self.reward.shape[3]

    @property
    def shared_reward(self) -> bool:
        """True when all agents share one reward function (the paper's Assumption 1-(5))."""
        return bool(np.all(self.reward == self.reward[:1]))

    # ---- derived tables ----------------------------------------------------------------------
    def joint_allowed(self) -> np.ndarray:
        """``(S, |B|)`` boolean: the joint perturbation ``b`` is allowed in ``s``."""
        jb = self.joint_perturbation_index
        ok = np.ones((self.num_states, self.num_joint_perturbations), dtype=bool)
        for i, m in enumerate(self.allowed):
            ok &= m[:, jb[:, i]]
        return ok

    def observations(self) -> np.ndarray:
        """``(S, |B|, N)``: the observed state of every agent for each true state and joint ``b``."""
        jb = self.joint_perturbation_index
        return np.stack([f[:, jb[:, i]] for i, f in enumerate(self.perturbation)], axis=-1)

    def expected_reward(self) -> np.ndarray:
        """``(N, S, |A|, |B|)`` (rewards are deterministic given ``(s, a, b)`` here)."""
        return self.reward


def two_player_game(*, gamma: float = 0.99, epsilon: float = 1.0) -> TabularMGSPA:
    """The paper's two-player game as an MG-SPA.

    States ``s0, s1`` (placed at 0 and 1), actions ``{0, 1}`` for both players; shared reward 1 when
    the actions match in ``s0`` or differ in ``s1``. Each player has a state adversary with
    ``B = {0, 1}``: ``b = 1`` flips the observed state. ``epsilon`` is the radius of the perturbation
    ball ``B(ε, s) = {s' : |s - s'| <= ε}``: with ``epsilon >= 1`` (the paper: ``ε = ||S||``) the flip is
    allowed, with ``epsilon < 1`` (e.g. 0) only ``b = 0`` is, so the adversaries have no power.

    Args:
        gamma: discount factor (paper: 0.99).
        epsilon: perturbation radius, ``>= 0``.

    Transitions follow the main text ("the state switches only when the players get the reward").
    The appendix's table (``s1`` next iff the actions match, in either state) gives the same kernel:
    checked case by case in tests/test_tabular.py and docs/rmaq.md.

    Examples:
        >>> g = two_player_game()
        >>> float(g.reward[0, 0, 0, 0]), float(g.reward[0, 1, 0, 0])  # s0 match / s1 match
        (1.0, 0.0)
    """
    if not np.isfinite(epsilon) or epsilon < 0:
        raise ValueError(f"epsilon must be a finite number >= 0, got {epsilon!r}")
    r = np.zeros((2, 2, 2, 2, 2, 2))  # (agent, s, a1, a2, b1, b2)
    p = np.zeros((2, 2, 2, 2, 2, 2))  # (s, a1, a2, b1, b2, s')
    for s in range(2):
        for a1 in range(2):
            for a2 in range(2):
                success = (a1 == a2) if s == 0 else (a1 != a2)
                r[:, s, a1, a2] = float(success)
                nxt = 1 - s if success else s  # main text: switch only when rewarded
                p[s, a1, a2, :, :, nxt] = 1.0
    flip = np.array([[0, 1], [1, 0]])  # f(s, b): b = 1 shows the other state
    allow_flip = epsilon >= 1.0
    allowed = np.array([[True, allow_flip], [True, allow_flip]])
    return TabularMGSPA(
        reward=r,
        transition=p,
        perturbation=(flip, flip.copy()),
        allowed=(allowed, allowed.copy()),
        action_sizes=(2, 2),
        perturbation_sizes=(2, 2),
        gamma=gamma,
        state_names=("s0", "s1"),
    )


# ----------------------------------------------------------------------------------------------
# torchrl environment
# ----------------------------------------------------------------------------------------------
import torch  # noqa: E402  (kept below the numpy model so the model reads first)
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402


class TabularMGSPAEnv(EnvBase):
    """A finite MG-SPA as a torchrl env: one group of agents, discrete actions, built-in state adversaries.

    The state adversaries see the true state and act *before* the agents (the observation an agent
    acts on is already perturbed), so they are not part of the action: their policy
    ``ρ^ĩ(b | s)`` is given to the env (``adversary_policy``, shape ``(N, S, max|B|)``, rows summing
    to one over allowed ``b``; default: never perturb, ``b = 0``) and can be changed with
    :meth:`set_adversary_policy`. At reset and after every step the env samples ``b`` from it and
    emits, per agent:

    * ``(group, "observation")``: one-hot of the perturbed state ``s̃^i = f(s, b^ĩ)`` (what policies read),
    * ``(group, "true_observation")``: one-hot of the true state ``s``,
    * ``(group, "perturbation")``: one-hot of ``b^ĩ`` (the state adversary's action),

    and reads ``(group, "action")`` (one-hot, ``(N, max|A|)``). ``("next", group, "reward")`` is
    ``r^i(s, a, b)`` of shape ``(N, 1)``; done flags are at the root and at the group's shape.
    Episodes are truncated after ``max_steps`` (paper: 25). Unbatched (``batch_size=[]``).

    Args:
        game: the model.
        group: group name (default ``"agents"``).
        adversary_policy: ``(N, S, max|B|)`` array; ``None`` = no perturbation.
        max_steps: episode length.
        seed: seed of the env's own generator (initial state and ``b`` sampling).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = TabularMGSPAEnv(two_player_game(), seed=0)
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "agents", "reward"].shape
        torch.Size([3, 2, 1])
    """

    def __init__(
        self,
        game: TabularMGSPA,
        *,
        group: str = "agents",
        adversary_policy: np.ndarray | None = None,
        max_steps: int = 25,
        seed: int | None = None,
    ) -> None:
        if not isinstance(game, TabularMGSPA):
            raise ValueError(f"game must be a TabularMGSPA, got {type(game).__name__}")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        super().__init__(batch_size=torch.Size([]))
        self.game = game
        self.group = group
        self.max_steps = max_steps
        n, n_s = game.num_agents, game.num_states
        self._na = max(game.action_sizes)
        self._nb = max(game.perturbation_sizes)
        self._rng = np.random.default_rng(seed)
        self.set_adversary_policy(adversary_policy)
        g = group
        obs = OneHot(n_s, shape=(n, n_s), dtype=torch.float32)
        self.observation_spec = Composite(
            {
                g: Composite(
                    observation=obs,
                    true_observation=obs.clone(),
                    perturbation=OneHot(self._nb, shape=(n, self._nb), dtype=torch.float32),
                    shape=(n,),
                ),
                "step_count": Bounded(0, max_steps, shape=(1,), dtype=torch.int64),
            }
        )
        self.action_spec = Composite({g: Composite(action=OneHot(self._na, shape=(n, self._na), dtype=torch.float32), shape=(n,))})
        self.reward_spec = Composite({g: Composite(reward=Unbounded(shape=(n, 1)), shape=(n,))})
        done = Categorical(2, shape=(1,), dtype=torch.bool)
        gdone = Categorical(2, shape=(n, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=done,
            terminated=done.clone(),
            truncated=done.clone(),
            **{g: Composite(done=gdone, terminated=gdone.clone(), truncated=gdone.clone(), shape=(n,))},
        )
        self._state = 0
        self._b = np.zeros(n, dtype=np.int64)
        self._t = 0

    def set_adversary_policy(self, adversary_policy: np.ndarray | None) -> None:
        """Replace the state adversaries' policy ``ρ^ĩ(b | s)`` (``(N, S, max|B|)``; ``None``: ``b = 0``)."""
        game = self.game
        n, n_s, nb = game.num_agents, game.num_states, max(game.perturbation_sizes)
        if adversary_policy is None:
            rho = np.zeros((n, n_s, nb))
            rho[..., 0] = 1.0
        else:
            rho = np.asarray(adversary_policy, dtype=float)
            if rho.shape != (n, n_s, nb):
                raise ValueError(f"adversary_policy must have shape {(n, n_s, nb)}, got {rho.shape}")
            if np.any(rho < -1e-12) or np.any(np.abs(rho.sum(-1) - 1) > 1e-8):
                raise ValueError("adversary_policy rows must be probability distributions over b")
        for i, (m, nbi) in enumerate(zip(game.allowed, game.perturbation_sizes)):
            mass = np.where(np.pad(m, ((0, 0), (0, nb - nbi))), 0.0, rho[i]).sum()
            if mass > 1e-9:
                raise ValueError(f"adversary_policy[{i}] puts mass on perturbations outside the constraint set")
        self._rho = rho

    def _perturb(self) -> None:
        cum = self._rho[:, self._state].cumsum(-1)
        u = self._rng.random((self.game.num_agents, 1))
        self._b = (u > cum).sum(-1).clip(max=self._rho.shape[-1] - 1)

    def _obs_td(self) -> dict:
        game, n = self.game, self.game.num_agents
        eye_s = torch.eye(game.num_states)
        obs_idx = [int(game.perturbation[i][self._state, self._b[i]]) for i in range(n)]
        return {
            "observation": eye_s[obs_idx],
            "true_observation": eye_s[[self._state] * n],
            "perturbation": torch.eye(self._nb)[self._b.tolist()],
        }

    def _done_td(self, truncated: bool) -> dict:
        n = self.game.num_agents
        t = torch.tensor([truncated])
        f = torch.zeros(1, dtype=torch.bool)
        return {
            "done": t.clone(),
            "terminated": f.clone(),
            "truncated": t.clone(),
            "group": {"done": t.expand(n, 1).clone(), "terminated": f.expand(n, 1).clone(), "truncated": t.expand(n, 1).clone()},
        }

    def _make_td(self, extra: dict, truncated: bool) -> TensorDict:
        d = self._done_td(truncated)
        group = {**self._obs_td(), **d.pop("group"), **extra}
        return TensorDict(
            {self.group: TensorDict(group, batch_size=[self.game.num_agents]), "step_count": torch.tensor([self._t]), **d},
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        self._state = int(self._rng.choice(self.game.num_states, p=self.game.initial))
        self._t = 0
        self._perturb()
        return self._make_td({}, truncated=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        game = self.game
        act = tensordict.get((self.group, "action"))
        a = act.argmax(-1).cpu().numpy() if act.is_floating_point() or act.ndim > 1 else act.cpu().numpy()
        for i, na in enumerate(game.action_sizes):
            if a[i] >= na:
                raise ValueError(f"agent {i} chose action {int(a[i])} outside its action set of size {na}")
        ja = int(np.ravel_multi_index(tuple(a), game.action_sizes))
        jb = int(np.ravel_multi_index(tuple(self._b), game.perturbation_sizes))
        rew = torch.as_tensor(game.reward[:, self._state, ja, jb], dtype=torch.float32).unsqueeze(-1)
        probs = game.transition[self._state, ja, jb]
        self._state = int(self._rng.choice(game.num_states, p=probs))
        self._t += 1
        self._perturb()
        return self._make_td({"reward": rew}, truncated=self._t >= self.max_steps)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
