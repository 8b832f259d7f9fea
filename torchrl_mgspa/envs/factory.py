"""``make_env``: one factory for the MG-SPA particle environments on the mpe2 and VMAS backends.

Both backends give the same layout seen from outside, per group ``g`` with ``n`` agents:

* ``(g, "observation")`` ``(*B, n, obs_dim)``, ``(g, "action")`` ``(*B, n, act_dim)`` (continuous),
* ``("next", g, "reward")`` ``(*B, n, 1)``,
* ``(g, "done")``, ``(g, "terminated")``, ``(g, "truncated")`` ``(*B, n, 1)`` beside the root flags,

with the same group names (mpe2's name prefixes: ``"agent"``, ``"adversary"``, ``"speaker"``, ...).

Differences that remain (see docs/environments.md):

* batch: mpe2 runs one env per process step; ``num_envs > 1`` stacks copies (batch
  ``(num_envs,)``) in :class:`~torchrl_mgspa.envs.MPE2VecEnv` (``vectorized=True``, the default)
  or torchrl's :class:`~torchrl.envs.SerialEnv` (``vectorized=False``), which agree entry by entry;
  ``num_envs == 1`` is the bare wrapper (batch ``()``). VMAS is vectorised: batch ``(num_envs,)``
  always.
* actions: mpe2's continuous action is ``Box(0, 1)`` over (no-op, ±x, ±y[, comm]); VMAS's is a force
  in ``[-1, 1]²`` (plus comm where the task has one). Observation sizes mostly agree but not always.
* truncation: VMAS marks the horizon as *terminated*; here VMAS is built without a horizon and a
  torchrl :class:`~torchrl.envs.transforms.StepCounter` sets ``truncated`` at ``max_steps`` (as mpe2
  does), so bootstrapping is the same on both. The VMAS env therefore also carries ``"step_count"``.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import warnings
from typing import Any

import torch
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Compose, StepCounter

from torchrl_mgspa.envs.group_done import GroupDone
from torchrl_mgspa.envs.scenarios import ScenarioSpec, resolve_scenario

__all__ = ["BACKENDS", "make_env", "group_map_from_names"]

#: accepted values of ``backend``
BACKENDS = ("mpe2", "vmas")

# VMAS names simple_world_comm's leader "lead_adversary_0", mpe2 "leadadversary_0"; the group is
# named as on mpe2 so that both backends show the same groups.
_VMAS_GROUP_RENAME = {"lead_adversary": "leadadversary"}

# Set by make_env itself; a scenario keyword of the same name would silently fight it.
_RESERVED_MPE2 = frozenset({"continuous_actions", "max_cycles", "render_mode"})
_RESERVED_VMAS = frozenset({"num_envs", "continuous_actions", "max_steps", "seed", "device", "wrapper"})


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def group_map_from_names(agent_names: list[str]) -> dict[str, list[str]]:
    """Group agents by name prefix, the rule PettingZoo's parallel wrapper applies to mpe2.

    ``"agent_0"``, ``"agent_1"`` -> group ``"agent"``; a name without an ``_<int>`` suffix gets a
    group of its own. Applying the same rule to VMAS's agent names (which follow mpe2's) gives the
    same groups on both backends.

    Examples:
        >>> group_map_from_names(["adversary_0", "agent_0", "agent_1"])
        {'adversary': ['adversary_0'], 'agent': ['agent_0', 'agent_1']}
    """
    groups: dict[str, list[str]] = {}
    for name in agent_names:
        prefix, _, index = name.rpartition("_")
        group = prefix if prefix and index.isdigit() else name
        groups.setdefault(group, []).append(name)
    return groups


def _import_attr(path: str):
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


# --------------------------------------------------------------------------------------------- mpe2
def _mpe2_kwargs(spec: ScenarioSpec, scenario_kwargs: dict) -> tuple[Any, dict]:
    module = importlib.import_module(spec.mpe2_module_path)
    kwargs = {**spec.mpe2_kwargs, **scenario_kwargs}
    params = inspect.signature(module.raw_env.__init__).parameters
    allowed = sorted(p for p in params if p != "self" and p not in _RESERVED_MPE2)
    for key in kwargs:
        if key in _RESERVED_MPE2:
            hint = "use max_steps" if key == "max_cycles" else "make_env sets it"
            raise ValueError(f"scenario keyword {key!r} is set by make_env ({hint}); allowed keywords for "
                             f"{spec.mpe2_module_name}: {', '.join(allowed)}")
        if key not in params:
            raise ValueError(f"unknown scenario keyword {key!r} for {spec.mpe2_module_name} (mpe2 backend); "
                             f"allowed: {', '.join(allowed)}")
    return module, kwargs


def _make_one_mpe2(module, kwargs: dict, *, max_steps: int, seed: int | None, device) -> EnvBase:
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    try:
        pz_env = module.parallel_env(continuous_actions=True, max_cycles=max_steps, **kwargs)
    except (AssertionError, TypeError) as err:
        # mpe2 checks its keyword values with bare asserts
        raise ValueError(f"invalid scenario keywords {kwargs} for {module.__name__}: {err}") from err
    with warnings.catch_warnings():
        # torchrl warns that it was tested on pettingzoo 1.24; 1.27 + mpe2 is checked by our tests.
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(pz_env, use_mask=False, categorical_actions=False, seed=seed, device=device)


def _make_mpe2(spec, *, num_envs, seed, max_steps, device, scenario_kwargs, vectorized=True,
               batched=False) -> EnvBase:
    module, kwargs = _mpe2_kwargs(spec, scenario_kwargs)
    if num_envs == 1 and not batched:
        return _make_one_mpe2(module, kwargs, max_steps=max_steps, seed=seed, device=device)
    if vectorized:
        from torchrl_mgspa.envs.mpe2_vec import MPE2VecEnv

        # Same specs, seeds and rollouts as the SerialEnv below (tests/test_mpe2_vec.py), without
        # its per-copy, per-step wrapper bookkeeping, which costs more than the mpe2 step itself.
        try:
            return MPE2VecEnv(module, num_envs=num_envs, max_steps=max_steps, seed=seed, device=device, **kwargs)
        except (AssertionError, TypeError) as err:
            # mpe2 checks its keyword values with bare asserts
            raise ValueError(f"invalid scenario keywords {kwargs} for {module.__name__}: {err}") from err
    # SerialEnv, not ParallelEnv: a PettingZoo step is too small to pay for the inter-process
    # round trip of every step, and process start-up adds seconds. Each copy gets seed + i.
    fns = [
        functools.partial(_make_one_mpe2, module, kwargs, max_steps=max_steps,
                          seed=None if seed is None else seed + i, device=device)
        for i in range(num_envs)
    ]
    return SerialEnv(num_envs, fns, device=device)


# --------------------------------------------------------------------------------------------- vmas
def _make_vmas(spec, *, num_envs, seed, max_steps, device, scenario_kwargs) -> EnvBase:
    if spec.vmas_scenario is None:
        raise ValueError(f"scenario {spec.name!r} has no VMAS port; use backend='mpe2'")
    try:
        import vmas

        from torchrl_mgspa.envs.vmas_direct import DirectVmasWrapper
    except ImportError as err:
        raise ImportError("the vmas backend needs the optional dependency vmas: "
                          "pip install torchrl_mgspa[vmas]") from err
    for key in scenario_kwargs:
        if key in _RESERVED_VMAS:
            raise ValueError(f"scenario keyword {key!r} is set by make_env; pass it to make_env directly")
    kwargs = {**spec.vmas_kwargs, **scenario_kwargs}
    scenario = spec.vmas_scenario
    if ":" in scenario:
        scenario = _import_attr(scenario)()
    with warnings.catch_warnings():
        # VMAS only warns about keywords the scenario did not use; make it the ValueError it will be.
        warnings.filterwarnings("error", message=".*passed but not used by the scenario")
        try:
            venv = vmas.make_env(scenario, num_envs=num_envs, device=device, continuous_actions=True,
                                 max_steps=None, seed=seed, **kwargs)
        except (UserWarning, TypeError, AssertionError) as err:
            raise ValueError(f"invalid scenario keywords {kwargs} for VMAS {spec.vmas_scenario}: {err}") from err
    group_map = {_VMAS_GROUP_RENAME.get(g, g): names
                 for g, names in group_map_from_names([a.name for a in venv.agents]).items()}
    # VmasWrapper with a leaner step (same entries; see envs/vmas_direct.py)
    base = DirectVmasWrapper(venv, categorical_actions=False, group_map=group_map)
    group_sizes = {g: len(names) for g, names in group_map.items()}
    # VMAS would report its horizon as termination; count steps ourselves so that the horizon is a
    # truncation, as on mpe2 (see the module docstring).
    return TransformedEnv(base, Compose(StepCounter(max_steps=max_steps), GroupDone(group_sizes)))


def make_env(
    scenario: str,
    *,
    backend: str = "mpe2",
    num_envs: int = 1,
    seed: int | None = None,
    max_steps: int = 25,
    device: str | torch.device = "cpu",
    vectorized: bool = True,
    batched: bool = False,
    **scenario_kwargs: Any,
) -> EnvBase:
    """Build a particle environment with continuous actions and one nested entry per agent group.

    Args:
        scenario: a short name of :data:`~torchrl_mgspa.envs.SCENARIOS` (``"cc"``, ``"cn"``,
            ``"cn+"``, ``"pd"``, ``"pd+"``, ``"ka"``, ``"ka+"``, ``"pp"``, ``"pp+"``, ``"nc"``) or an
            mpe2 module name (``"simple_crypto_v3"``, ...).
        backend: ``"mpe2"`` (PettingZoo through torchrl's PettingZooWrapper) or ``"vmas"``
            (vectorised, needs the ``vmas`` extra).
        num_envs: number of environments in the batch. mpe2: ``1`` gives an unbatched env (see
            ``batched``), more gives a batch of copies seeded ``seed, seed+1, ...`` (see
            ``vectorized``); VMAS: the vectorised batch size.
        seed: seed of the first reset (and of the copies' resets that follow it); ``None``: unseeded.
        max_steps: episode length; the step that reaches it is flagged ``truncated`` (not
            ``terminated``) on both backends.
        device: the device of the returned tensors (VMAS also simulates there).
        vectorized: mpe2 with ``num_envs > 1`` only: ``True`` steps the copies in one
            :class:`~torchrl_mgspa.envs.MPE2VecEnv` (one TensorDict a step), ``False`` in torchrl's
            :class:`~torchrl.envs.SerialEnv` of PettingZooWrappers. Both give the same specs and,
            for the same seed and actions, the same rollouts; the first is several times faster.
            Ignored for an unbatched env and for VMAS.
        batched: mpe2 with ``num_envs == 1`` only: ``False`` gives the bare PettingZooWrapper (batch
            ``()``); ``True`` gives a batch of one copy (batch ``(1,)``, built as ``vectorized`` says),
            with the same rollouts. The trainer asks for it: one env of one copy then runs the same
            code as ``num_envs`` copies. Ignored for VMAS (always
            batched).
        **scenario_kwargs: keyword arguments of the backend's scenario, overriding the table's
            (mpe2: ``parallel_env``'s, e.g. ``N=4``; VMAS: the scenario's, e.g. ``n_agents=4``).

    Returns:
        a torchrl :class:`~torchrl.envs.EnvBase`.

    Raises:
        ValueError: unknown ``scenario`` or ``backend``, ``num_envs`` or ``max_steps`` below 1,
            ``vectorized`` or ``batched`` not a bool, or a scenario keyword the backend does not know.
        ImportError: ``backend="vmas"`` without vmas installed.

    Examples:
        >>> env = make_env("pd", seed=0)
        >>> sorted(env.group_map)
        ['adversary', 'agent']
        >>> env.reset()["agent", "observation"].shape
        torch.Size([2, 10])
        >>> venv = make_env("pd", backend="vmas", num_envs=4, seed=0)
        >>> venv.reset()["agent", "done"].shape
        torch.Size([4, 2, 1])
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    _check_positive_int("num_envs", num_envs)
    _check_positive_int("max_steps", max_steps)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    if not isinstance(vectorized, bool):
        raise ValueError(f"vectorized must be True or False, got {vectorized!r}")
    if not isinstance(batched, bool):
        raise ValueError(f"batched must be True or False, got {batched!r}")
    spec = resolve_scenario(scenario, backend=backend)
    common = dict(num_envs=num_envs, seed=seed, max_steps=max_steps, device=torch.device(device),
                  scenario_kwargs=scenario_kwargs)
    if backend == "mpe2":
        return _make_mpe2(spec, vectorized=vectorized, batched=batched, **common)
    return _make_vmas(spec, **common)
