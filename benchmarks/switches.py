"""In-process A/B of single optimisations: each one switched on and off in the SAME process.

The machine's speed drifts by ±10-40 % between runs (docs/performance.md), more than most single
optimisations are worth, so a before/after pair of separate runs cannot resolve them. Here both
variants are built once and timed in interleaved blocks (``micro_costs.interleaved``); only the
switch differs. Modes (W1's configuration, BenchMARL-equal work unless said otherwise; M3DDPG and
RMAAC with per-agent networks, as ``throughput.py --round-costs``):

* ``direct-actor``: one update round (``Trainer._gradient_round`` on fresh minibatches) with the
  losses calling make_actors' actors directly vs through their tensordict modules (forced by
  switching the layout check off); ``--workload W3 --algo A`` for the paper's schedule.
* ``vmas-step``: one collector batch with ``DirectVmasWrapper``'s step vs torchrl's
  ``VmasWrapper._step`` (the direct plan switched off).
* ``vmas-rng``: one collector batch with VMAS's step under ``DirectVmasWrapper``'s torch-only
  random-state swap vs under VMAS's own ``local_seed`` (torch, numpy and Python states).
* ``shared-row``: 8 update rounds (fresh minibatches) with a shared-parameter critic evaluating
  ONE joint vector when every agent reads it (``CentralisedCritic.forward``'s row path) vs the
  network on the expanded input (its backward materialises a select of the expand).
* ``own-slots``: 2 update rounds of W3 (``--algo``, default rmaac) with the critic's own-slot
  pre-activation kept agent-major (the package's) vs batch-major (transposed for every add and
  back for the per-agent matmuls; the code before it, kept here as the reference).
* ``direct-adversary``: RMAAC's state adversaries on a W3 minibatch (``RMAACLoss._perturbations``,
  every group) with plain StateAdversaries called directly (the package's) vs through ``_run``
  (a new TensorDict, the exploration context and the module; the direct-call check switched off).
* ``relu-plan``: 8 M3DDPG update rounds of W2 (fresh minibatches) with ``FusedMultiAgentMLP``'s
  ``Linear (ReLU Linear)*`` layer plan worked out once (the package's) vs on every call (the code
  before it, kept here as the reference).
* ``packed-storage``: one ``buffer.sample()`` at W2's average fill (``--fill``, default 60 000)
  from the Trainer's ``RowPackedTensorStorage`` vs torchrl's ``LazyTensorStorage`` holding the same
  transitions, each right after a sweep over 32 MB of other memory (timed too, the same in both), as
  the gradient steps between two samples of a run leave the caches.
* ``records``: the 60 episode records of one W1 collector batch built in one pass
  (``episode_records_from_tensordict``, the Trainer's) vs episode by episode (``unbind`` and
  ``episode_record_from_tensordict`` per episode, the Trainer before it).
* ``traj-ids``: one collector batch with ``track_traj_ids=False`` (the package's) vs ``True``
  (torchrl's default).
* ``aliases``: one ``buffer.sample()`` from a buffer filled to ``--fill`` transitions (default
  60 000, W1's average fill) storing the true observations once (``AliasedEntries``) vs twice.
* ``inplace-act``: update rounds of ``--workload``/``--algo`` (8; W3: 2) with the fused networks'
  ReLUs overwriting their own fresh layer outputs (``actors._activate``, the package's) vs
  writing a new tensor (the code before it).
* ``own-slot-add``: the same rounds with the critics' own-slot products added to the round's fixed
  first-layer part inside the batched matmul (``first_layer_own_slots(add_to=...)``, the
  package's) vs a product, then an add (the code before it, kept here as the reference).
* ``own-slot-inplace``: the same rounds (default ``--algo rmaac``) with a critic's second own-slot
  product (RMAAC's perturbation slot, after the action slot) added INTO the fresh sum of the first
  (``first_layer_own_slots(inplace=True)``, the package's) vs into a copy of it (the code before).
* ``diagnostics``: the same rounds (default ``--algo rmaac``) with the losses' ``perturbation_size``
  diagnostic left out (``diagnostics=False``, what the Trainer passes) vs computed every step.
* ``relu-min-abs``: M3DDPG update rounds (default ``--workload W2 --algo m3ddpg``) with
  ``relu_pass`` taking each hidden pre-activation's ``min |z|`` as it is made and its later ReLUs
  in place (the package's) vs keeping the pre-activations, out-of-place ReLUs and
  ``certify_affine`` reading them afterwards (the code before it, kept here as the reference).
* ``m3ddpg-own-slot-add``: M3DDPG update rounds (default ``--workload W2 --algo m3ddpg``) with the
  closed form's own-slot product added to the first-layer part inside the batched matmul
  (``first_layer_own_slots(add_to=...)``, the package's) vs a product, then an add (the code before).
* ``vs-plain``: not a switch but the reference: our W1 update round against the same round written
  as plain PyTorch (``plain_round.py`` at VMAS CN's sizes), side by side.

Examples:
    python benchmarks/switches.py direct-actor
    python benchmarks/switches.py direct-actor --workload W3 --algo rmaac --blocks 3
    python benchmarks/switches.py vmas-step --blocks 10 --json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from micro_costs import interleaved  # noqa: E402  (the benchmarks' interleaved timing)

__all__ = ["MODES", "main"]


def _trainer(workload: str, algo: str, tmp: str, *, buffer_size: int | None = None, fill_batches: int = 3):
    import throughput
    from torchrl_mgspa.training.build import make_collector
    from torchrl_mgspa.training.trainer import Trainer

    w = throughput.WORKLOADS[workload]
    per_batch = w["num_envs"] * throughput.MAX_STEPS
    # W1/W2 MADDPG: BenchMARL's equal work; M3DDPG/RMAAC and W3: the round costs' per-agent defaults
    kw = {"share_params": True, "other_actions": "policy"} if workload in ("W1", "W2") and algo == "maddpg" else {}
    cfg = throughput.workload_config(workload, algo, frames=4 * per_batch, batch_size=1024,
                                     buffer_size=buffer_size or max(8 * per_batch, 4096), seed=0, **kw)
    trainer = Trainer(cfg, Path(tmp) / "run")
    collector = make_collector(trainer.parts.env, trainer.parts.policy, frames_per_batch=per_batch, device=cfg.device)
    batches = iter(collector)
    for _ in range(max(fill_batches, 2048 // per_batch + 1)):
        trainer.buffer.extend(trainer._stored(next(batches).reshape(-1)))
    return trainer, batches, per_batch


def _patched(patches: list, fn):
    """``fn`` as a callable that runs with every ``(owner, attribute, replacement)`` of ``patches``
    set (none: as the package is) and puts the originals back afterwards, also on an error. An owner
    that is a dict (an instance's ``__dict__``) has the item replaced instead of an attribute."""
    def get(owner, name):
        return owner[name] if isinstance(owner, dict) else getattr(owner, name)

    def put(owner, name, value):
        if isinstance(owner, dict):
            owner[name] = value
        else:
            setattr(owner, name, value)

    def run():
        saved = [(owner, name, get(owner, name)) for owner, name, _ in patches]
        for owner, name, value in patches:
            put(owner, name, value)
        try:
            fn()
        finally:
            for owner, name, value in saved:
                put(owner, name, value)
    return run


def _rounds(trainer, samples):
    """One ``Trainer._gradient_round`` per minibatch of ``samples``."""
    def run():
        for s in samples:
            trainer._gradient_round(s)
    return run


def _direct_actor(args, tmp):
    import torchrl_mgspa.objectives.common as common

    trainer, _, _ = _trainer(args.workload, args.algo, tmp)
    rounds = _rounds(trainer, [trainer.buffer.sample() for _ in range(8)])
    return {"direct actor calls (8 rounds)": _patched([], rounds),
            "tensordict modules (8 rounds)": _patched([(common, "direct_actor_keys", lambda actor: None)], rounds)}


def _vmas_step(args, tmp):
    trainer, batches, _ = _trainer("W1", "maddpg", tmp)
    base = trainer.parts.env.base_env
    if base._direct_plan() is None:
        raise SystemExit("switches: the env's DirectVmasWrapper has no direct plan")
    batch = lambda: next(batches)  # noqa: E731
    return {"DirectVmasWrapper step (1 batch)": _patched([], batch),
            "VmasWrapper step (1 batch)": _patched([(base.__dict__, "_direct_plan_cache", None)], batch)}


def _vmas_rng(args, tmp):
    trainer, batches, _ = _trainer("W1", "maddpg", tmp)
    base = trainer.parts.env.base_env
    base._direct_plan()
    if getattr(base.__dict__["_direct_env_step"], "__self__", None) is base._env:
        raise SystemExit("switches: the env's DirectVmasWrapper does not use the lean VMAS step")
    batch = lambda: next(batches)  # noqa: E731
    return {"torch-only RNG swap (1 batch)": _patched([], batch),
            "VMAS local_seed (1 batch)": _patched([(base.__dict__, "_direct_env_step", base._env.step)], batch)}


def _shared_row(args, tmp):
    from torchrl_mgspa.modules.critics import CentralisedCritic

    trainer, _, _ = _trainer("W1", "maddpg", tmp)

    def expanded(self, tensordict):
        tensordict.set(self.out_keys[0], self.net(self.joint_input(tensordict)))
        return tensordict

    rounds = _rounds(trainer, [trainer.buffer.sample() for _ in range(8)])
    return {"one joint vector (8 rounds)": _patched([], rounds),
            "expanded input (8 rounds)": _patched([(CentralisedCritic, "forward", expanded)], rounds)}


def _own_slots(args, tmp):
    from torchrl_mgspa.modules.critics import CentralisedCritic

    trainer, _, _ = _trainer("W3", args.algo, tmp)

    def static_batch_major(self, tensordict, keys):
        pre = self.net.first_layer_block(self.joint_input(tensordict), 0, self.joint_dim, bias=True)
        for key in keys:
            pre = pre - self.net.first_layer_own_slots(tensordict.get(key), self.column_offset(key))
        return pre

    def forward_batch_major(self, tensordict, static, owns):
        pre = static
        for key, own in owns.items():
            pre = pre + self.net.first_layer_own_slots(own, self.column_offset(key))
        tensordict.set(self.out_keys[0], self.net.forward_from_first_layer(pre))
        return tensordict

    rounds = _rounds(trainer, [trainer.buffer.sample() for _ in range(2)])
    batch_major = [(CentralisedCritic, "own_slot_static", static_batch_major),
                   (CentralisedCritic, "forward_with_own_slots", forward_batch_major)]
    return {"agent-major own slots (2 rounds)": _patched([], rounds),
            "batch-major own slots (2 rounds)": _patched(batch_major, rounds)}


def _direct_adversary(args, tmp):
    import torch

    import torchrl_mgspa.objectives.rmaac as rmaac

    trainer, _, _ = _trainer("W3", "rmaac", tmp)
    loss, sample = trainer.parts.loss, trainer.buffer.sample()

    def perturbations():
        with torch.no_grad():
            loss._perturbations(loss.adversary_network_params, sample)

    return {"direct StateAdversary call": _patched([], perturbations),
            "through _run": _patched([(rmaac, "_direct_adversary", lambda adv: False)], perturbations)}


def _relu_plan(args, tmp):
    from torch import nn

    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    trainer, _, _ = _trainer("W2", "m3ddpg", tmp)

    def every_call(self):
        plan = self._plan if self._plan is not None else self._shared_plan
        if plan is None or len(plan) % 2 == 0:
            return None
        for idx, (kind, item) in enumerate(plan):
            if (idx % 2 == 0 and kind != "linear") or (idx % 2 == 1 and (kind != "act" or type(item) is not nn.ReLU)):
                return None
        names = [item for kind, item in plan if kind == "linear"]
        return names if self.params.get((names[-1], "weight")).shape[-2] == 1 else None

    rounds = _rounds(trainer, [trainer.buffer.sample() for _ in range(8)])
    return {"plan worked out once (8 rounds)": _patched([], rounds),
            "plan on every call (8 rounds)": _patched([(FusedMultiAgentMLP, "_relu_linears", every_call)], rounds)}


def _workload_rounds(args, tmp):
    trainer, _, _ = _trainer(args.workload, args.algo, tmp)
    n = 2 if args.workload == "W3" else 8
    return _rounds(trainer, [trainer.buffer.sample() for _ in range(n)]), n


def _inplace_act(args, tmp):
    import torchrl_mgspa.modules.actors as actors

    rounds, n = _workload_rounds(args, tmp)
    return {f"in-place activations ({n} rounds)": _patched([], rounds),
            f"out-of-place activations ({n} rounds)": _patched([(actors, "_activate", lambda act, h, owned: act(h))],
                                                                rounds)}


def _own_slot_add(args, tmp):
    from torchrl_mgspa.modules.critics import CentralisedCritic

    def separate_products(self, tensordict, static, owns):  # the code before: a product, then an add
        agent_major = not self.net.share_params
        pre = static
        for key, own in owns.items():
            pre = pre + self.net.first_layer_own_slots(own, self.column_offset(key), agent_major=agent_major)
        if agent_major:
            out = self.net.forward_from_first_layer(pre, agent_major=True)
            tensordict.set(self.out_keys[0], out.reshape(*tensordict.batch_size, self.n_agents, out.shape[-1]))
        else:
            tensordict.set(self.out_keys[0], self.net.forward_from_first_layer(pre))
        return tensordict

    rounds, n = _workload_rounds(args, tmp)
    return {f"own slots added in the matmul ({n} rounds)": _patched([], rounds),
            f"product, then add ({n} rounds)": _patched([(CentralisedCritic, "forward_with_own_slots",
                                                          separate_products)], rounds)}


def _packed_storage(args, tmp):
    import torch
    from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

    from torchrl_mgspa.training.aliases import AliasedEntries
    from torchrl_mgspa.training.build import stored_aliases

    trainer, batches, _ = _trainer("W2", "maddpg", tmp, buffer_size=max(args.fill, 4096), fill_batches=1)
    cfg, packed = trainer.config, trainer.buffer
    aliases = stored_aliases(trainer.parts.env, trainer.parts.loss.in_keys)
    plain = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size, device=cfg.device),
                                   sampler=RandomSampler(), batch_size=cfg.batch_size,
                                   transform=AliasedEntries(aliases) if aliases else None)
    batch = trainer._stored(next(batches).reshape(-1))
    plain.extend(trainer._stored(next(batches).reshape(-1)))  # (the packed one holds a batch already)
    while len(packed) < args.fill:  # the same transitions in both, slot for slot from here on
        packed.extend(batch)
        plain.extend(batch)
    other = torch.ones(8_000_000)

    def sample(buf):
        def run():
            other.mul_(1.0)
            buf.sample()
        return run

    return {"row-packed storage (sweep + sample)": sample(packed), "LazyTensorStorage (sweep + sample)": sample(plain)}


def _records(args, tmp):
    from torchrl_mgspa.loggers import episode_record_from_tensordict, episode_records_from_tensordict

    trainer, batches, _ = _trainer("W1", "maddpg", tmp)
    batch = next(batches)
    kw = dict(frames=0, groups=list(trainer.parts.specs), perturbation_norm=trainer.config.norm)
    return {
        "one pass (60 records)": lambda: episode_records_from_tensordict(batch, first_episode=0, **kw),
        "per episode (60 records)": lambda: [episode_record_from_tensordict(ep, episode=k, **kw)
                                             for k, ep in enumerate(batch.unbind(0))],
    }


def _traj_ids(args, tmp):
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType

    trainer, batches, per_batch = _trainer("W1", "maddpg", tmp)
    p = trainer.parts
    tracked = iter(Collector(p.env, p.policy, frames_per_batch=per_batch, total_frames=-1, device="cpu",
                             reset_at_each_iter=True, exploration_type=ExplorationType.RANDOM,
                             auto_register_policy_transforms=False, track_traj_ids=True))
    return {"track_traj_ids=False (1 batch)": lambda: next(batches), "track_traj_ids=True (1 batch)": lambda: next(tracked)}


def _aliases(args, tmp):
    from torchrl_mgspa.training.build import make_buffer

    trainer, batches, per_batch = _trainer("W1", "maddpg", tmp, buffer_size=max(args.fill, 4096), fill_batches=1)
    twice = make_buffer(trainer.config)
    twice.extend(trainer._stored(next(batches).reshape(-1)))
    while len(trainer.buffer) < args.fill:
        data = trainer._stored(next(batches).reshape(-1))
        trainer.buffer.extend(data)
        twice.extend(data)
    # one stored row, the buffer's own index entry included
    sizes = {name: sum(v.numel() * v.element_size() for v in buf.storage._storage[:1].values(True, True))
             for name, buf in (("aliased", trainer.buffer), ("twice", twice))}
    print(f"switches: fill {len(trainer.buffer)} / {len(twice)}, bytes per stored transition "
          f"{sizes['aliased']} (aliased) / {sizes['twice']} (twice)", file=sys.stderr)
    return {"true observations stored once (1 sample)": trainer.buffer.sample,
            "stored twice (1 sample)": twice.sample}


def _vs_plain(args, tmp):
    import plain_round

    trainer, _, _ = _trainer("W1", "maddpg", tmp)
    samples = [trainer.buffer.sample() for _ in range(8)]
    spec = trainer.parts.specs["agent"]
    plain = plain_round.make_plain_round(batch_size=1024, n=spec.n_agents, obs=spec.obs_dim, act=spec.action_dim)

    def ours():
        for s in samples:
            trainer._gradient_round(s)

    def reference():
        for _ in samples:
            plain()

    return {"our update round (8 rounds)": ours, "plain PyTorch round (8 rounds)": reference}


def _own_slot_inplace(args, tmp):
    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    package = FusedMultiAgentMLP.first_layer_own_slots

    def into_a_copy(self, x, start, *, agent_major=False, add_to=None, inplace=False):  # the code before
        return package(self, x, start, agent_major=agent_major, add_to=add_to)

    rounds, n = _workload_rounds(args, tmp)
    return {f"second own slot added in place ({n} rounds)": _patched([], rounds),
            f"second own slot into a copy ({n} rounds)": _patched([(FusedMultiAgentMLP, "first_layer_own_slots",
                                                                    into_a_copy)], rounds)}


def _diagnostics(args, tmp):
    from torchrl_mgspa.objectives.rmaac import RMAACLoss

    joint, adversary = RMAACLoss.loss_actor_and_adversary, RMAACLoss.loss_adversary
    rounds, n = _workload_rounds(args, tmp)
    return {f"no perturbation_size ({n} rounds)": _patched([], rounds),
            f"perturbation_size every step ({n} rounds)": _patched([
                (RMAACLoss, "loss_actor_and_adversary", lambda self, td, diagnostics=True: joint(self, td)),
                (RMAACLoss, "loss_adversary", lambda self, td, diagnostics=True: adversary(self, td))], rounds)}


def _relu_min_abs(args, tmp):
    import torch

    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP, ReluPass, _hidden_backward

    def late_relu_pass(self, pre, *, with_grad=True, with_min_abs=True):  # the code before
        names, params = self._relu_linears(), self.params
        with torch.no_grad():
            z, hidden, weights = pre, [pre], []
            for name in names[1:]:
                w, b = params.get((name, "weight")), params.get((name, "bias"))
                weights.append(w)
                h = torch.relu(z)
                z = (torch.baddbmm(b.unsqueeze(-2), h, w.transpose(-1, -2)) if w.ndim == 3
                     else torch.nn.functional.linear(h, w, b))
                hidden.append(z)
            value = hidden.pop()
            if not with_grad:
                return ReluPass(value=value, grad_pre=None, activations=hidden, min_abs=None)
            weights.insert(0, params.get((names[0], "weight")))
            last = weights[-1]
            first = last.expand(*value.shape[:-1], last.shape[-1]) if last.ndim == 2 else last.expand(-1, value.shape[-2], -1)
            delta = _hidden_backward(None, weights, [torch.nn.ReLU] * len(hidden), hidden, first_product=first)
        return ReluPass(value=value, grad_pre=delta, activations=hidden, min_abs=None)

    def late_certify(self, relu, step_norm, start, stop):  # reads the kept pre-activations
        with torch.no_grad():
            ok = None
            for z, reach in zip(relu.activations, self._affine_reach(start, stop)):
                good = z.abs().amin(-1) > step_norm * reach
                ok = good if ok is None else ok & good
        return ok

    rounds, n = _workload_rounds(args, tmp)
    return {f"min |z| as made, ReLUs in place ({n} rounds)": _patched([], rounds),
            f"pre-activations kept, certified after ({n} rounds)": _patched([
                (FusedMultiAgentMLP, "relu_pass", late_relu_pass),
                (FusedMultiAgentMLP, "certify_affine", late_certify)], rounds)}


def _m3ddpg_own_slot_add(args, tmp):
    from torchrl_mgspa.modules.actors import FusedMultiAgentMLP

    package = FusedMultiAgentMLP.first_layer_own_slots

    def product_then_add(self, x, start, *, agent_major=False, add_to=None, inplace=False):  # the code before
        out = package(self, x, start, agent_major=agent_major)
        return out if add_to is None else add_to + out

    rounds, n = _workload_rounds(args, tmp)
    return {f"own slot added in the matmul ({n} rounds)": _patched([], rounds),
            f"product, then add ({n} rounds)": _patched([(FusedMultiAgentMLP, "first_layer_own_slots",
                                                          product_then_add)], rounds)}


MODES = {"direct-actor": _direct_actor, "vmas-step": _vmas_step, "vmas-rng": _vmas_rng, "shared-row": _shared_row,
         "own-slots": _own_slots, "direct-adversary": _direct_adversary, "relu-plan": _relu_plan,
         "packed-storage": _packed_storage, "records": _records, "traj-ids": _traj_ids,
         "aliases": _aliases, "vs-plain": _vs_plain, "inplace-act": _inplace_act, "own-slot-add": _own_slot_add,
         "own-slot-inplace": _own_slot_inplace, "diagnostics": _diagnostics,
         "relu-min-abs": _relu_min_abs, "m3ddpg-own-slot-add": _m3ddpg_own_slot_add}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=tuple(MODES))
    parser.add_argument("--workload", choices=("W1", "W2", "W3"), default="W1",
                        help="direct-actor, inplace-act, own-slot-add, own-slot-inplace and diagnostics only")
    parser.add_argument("--algo", choices=("maddpg", "m3ddpg", "rmaac"), default=None,
                        help="direct-actor, inplace-act, own-slot-add (default maddpg); own-slots, own-slot-inplace, diagnostics (default rmaac)")
    parser.add_argument("--fill", type=int, default=60_000, help="aliases and packed-storage only: transitions in the buffers")
    parser.add_argument("--blocks", type=int, default=10)
    parser.add_argument("--per", type=int, default=3, help="calls per variant and block")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.algo is None:
        args.algo = "rmaac" if args.mode in ("own-slots", "own-slot-inplace", "diagnostics") else \
            "m3ddpg" if args.mode in ("relu-min-abs", "m3ddpg-own-slot-add") else "maddpg"
    if args.blocks < 1 or args.per < 1 or args.fill < 1:
        print("switches: error: --blocks, --per and --fill must be >= 1", file=sys.stderr)
        return 2
    import torch

    from torchrl_mgspa.training.malloc import tune_malloc

    tune_malloc()  # as Trainer.run() does
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="switches_") as tmp:
        result = interleaved(MODES[args.mode](args, tmp), blocks=args.blocks, per=args.per, warmup=1)
    if args.json:
        print(json.dumps({"mode": args.mode, "workload": args.workload, "algo": args.algo, "blocks": args.blocks,
                          "per": args.per, "results": result}))
    else:
        names = list(result)
        for name in names:
            r = result[name]
            print(f"{name:45s} median {r['median_us'] / 1e3:9.3f} ms   min {r['min_us'] / 1e3:9.3f} ms")
        a, b = (result[n]["median_us"] for n in names)
        print(f"ratio of medians (first / second): {a / b:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
