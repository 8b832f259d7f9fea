"""``mgspa train``: train RMAAC, MADDPG or M3DDPG on any scenario, with checkpoints and an MCAP log."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from torchrl_mgspa.training.config import (
    ADVERSARY_UPDATES,
    ALGOS,
    BACKENDS,
    NORMS,
    OTHER_ACTIONS,
    PERTURBATIONS,
    TrainConfig,
)

__all__ = ["config_from_args", "register", "resumed_config"]

# flag -> TrainConfig field, for the hyper-parameters that map one to one
_FIELDS = {
    "algo": "algo", "scenario": "scenario", "backend": "backend", "num_envs": "num_envs",
    "perturbation": "perturbation", "epsilon": "epsilon", "sigma": "sigma", "norm": "norm",
    "observation_noise": "observation_noise",
    "episodes": "episodes", "max_steps": "max_steps", "seed": "seed", "history": "history",
    "lr": "lr", "adv_lr": "adv_lr", "gamma": "gamma", "batch_size": "batch_size",
    "buffer_size": "buffer_size", "tau": "tau", "iterations": "iterations", "hidden": "hidden",
    "depth": "depth", "frames_per_update": "frames_per_update", "critic_steps": "critic_steps",
    "warmup_frames": "warmup_frames", "action_noise": "action_noise",
    "adversary_noise": "adversary_noise", "max_grad_norm": "max_grad_norm", "eps_opp": "eps_opp",
    "eps_team": "eps_team", "checkpoint_every": "checkpoint_every", "actor_reg": "actor_reg",
    "adversary_update": "adversary_update", "other_actions": "other_actions",
}


class _Defaults:
    """TrainConfig's field defaults without building one (which would import the env stack)."""

    def __init__(self) -> None:
        for f in dataclasses.fields(TrainConfig):
            if f.default is not dataclasses.MISSING:
                setattr(self, f.name, f.default)


def register(subparsers, name: str) -> None:
    d = _Defaults()
    p = subparsers.add_parser(
        name, help="train a robust (RMAAC) or baseline (MADDPG, M3DDPG) policy",
        description="Train on an MPE scenario. Defaults are the paper's Table tab_para; the update "
                    "schedule (one round every --frames-per-update frames after --warmup-frames) "
                    "follows its public code.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--algo", choices=ALGOS, default=d.algo,
                   help="rmaac: robust, trained against its state adversaries; maddpg, m3ddpg: the baselines (clean)")
    p.add_argument("--scenario", default=d.scenario,
                   help="short name (cc, cn, pd, ka, pp, nc, pp+, cn+, pd+, ka+; any case), an mpe2 module name "
                        "(simple_crypto_v3), or with --backend vmas a VMAS scenario (navigation); see `mgspa envs`")
    p.add_argument("--backend", choices=BACKENDS, default=d.backend,
                   help="mpe2 (PettingZoo) or vmas (vectorised; needs the [vmas] extra)")
    p.add_argument("--num-envs", type=int, default=d.num_envs, help="environments stepped side by side")
    p.add_argument("--perturbation", choices=PERTURBATIONS, default=d.perturbation, help="RMAAC's format: f1 linear or f2 gaussian")
    p.add_argument("--epsilon", type=float, default=d.epsilon, help="radius of the state adversaries' set")
    p.add_argument("--sigma", type=float, default=d.sigma, help="σ of the gaussian format")
    p.add_argument("--observation-noise", type=float, default=d.observation_noise,
                   help="maddpg, m3ddpg: train the actors on s + N(0, σ²I) (f2's noise without state adversaries); 0 = clean")
    p.add_argument("--norm", choices=NORMS, default=d.norm, help="the ε-set: linf box or l2 ball")
    p.add_argument("--episodes", type=int, default=d.episodes, help="training episodes")
    p.add_argument("--max-steps", type=int, default=d.max_steps, help="steps per episode")
    p.add_argument("--seed", type=int, default=d.seed, help="seeds torch, the envs and every noise source")
    p.add_argument("--history", type=int, default=d.history, help="observations stacked for history-dependent policies")
    p.add_argument("--lr", type=float, default=d.lr, help="actors' and critics' learning rate (Adam)")
    p.add_argument("--adv-lr", type=float, default=d.adv_lr, help="state adversaries' learning rate (Adam)")
    p.add_argument("--gamma", type=float, default=d.gamma, help="discount factor")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="replay samples per gradient step")
    p.add_argument("--buffer-size", type=int, default=d.buffer_size, help="replay capacity in transitions")
    p.add_argument("--tau", type=float, default=d.tau, help="soft target-update rate")
    p.add_argument("--iterations", type=int, default=d.iterations, help="actor/adversary steps per critic step")
    p.add_argument("--hidden", type=int, default=d.hidden, help="hidden units per layer")
    p.add_argument("--depth", type=int, default=d.depth, help="hidden layers")
    p.add_argument("--share-params", action="store_true",
                   help="one network per group (actors, critics, state adversaries) instead of one per agent")
    p.add_argument("--frames-per-update", type=int, default=d.frames_per_update,
                   help="env frames between two update rounds once the warm-up has ended")
    p.add_argument("--critic-steps", type=int, default=d.critic_steps, help="critic gradient steps per update round")
    p.add_argument("--warmup-frames", type=int, default=d.warmup_frames,
                   help="frames collected before the first update round (the paper's code: 1024 episodes)")
    p.add_argument("--action-noise", type=float, default=d.action_noise, help="std of the agents' exploration noise")
    p.add_argument("--adversary-noise", type=float, default=d.adversary_noise, help="std of the state adversaries' exploration noise, as a fraction of ε")
    p.add_argument("--max-grad-norm", type=float, default=d.max_grad_norm, help="0 disables clipping")
    p.add_argument("--eps-opp", type=float, default=d.eps_opp, help="M3DDPG step for opponents")
    p.add_argument("--eps-team", type=float, default=d.eps_team, help="M3DDPG step for teammates")
    p.add_argument("--actor-reg", type=float, default=d.actor_reg,
                   help="penalty on the actors' pre-squash outputs (openai/maddpg's 1e-3); 0 disables")
    p.add_argument("--adversary-update", choices=ADVERSARY_UPDATES, default=d.adversary_update,
                   help="RMAAC: actor and state-adversary steps at the same point (the paper's Algorithm) or one after the other")
    p.add_argument("--other-actions", choices=OTHER_ACTIONS, default=d.other_actions,
                   help="MADDPG's actor loss: the other agents' actions from the replay sample (Lowe et al.) "
                        "or from their current policies (torchrl's DDPG, BenchMARL)")
    p.add_argument("--no-reg", action="store_true", help="RMAAC without the regulariser through π (the public code)")
    p.add_argument("--no-critic-perturbation", action="store_true",
                   help="RMAAC ablation (method RM1-qsa): critics q(s, a) that do not read the state adversaries' "
                        "b; their gradient is then only the path through the agents' policies (needs the "
                        "regulariser, so not with --no-reg)")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="episodes; 0 = only at exit")
    p.add_argument("--no-save-buffer", action="store_true", help="do not checkpoint the replay buffer")
    p.add_argument("--out", default=None, help="run directory (default runs/ALGO-SCENARIO-sSEED)")
    p.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue the run in RUN_DIR")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads; the 2x64 networks gain nothing from more, and on a busy "
                        "2-core machine 2 threads made collection 8x slower")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--test-episodes", type=int, default=100,
                   help="after training, test the trained policy and its untrained networks on the same seeds "
                        "for this many episodes each (clean and, for RMAAC, under the run's state adversaries) "
                        "and print them side by side; 0 skips the test")
    p.set_defaults(func=_run)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed ``mgspa train`` arguments (validation happens in TrainConfig)."""
    kw = {field: getattr(args, flag) for flag, field in _FIELDS.items()}
    return TrainConfig(reg=not args.no_reg, critic_perturbation=not args.no_critic_perturbation,
                       save_buffer=not args.no_save_buffer, share_params=args.share_params, **kw)


#: flags of store_true switches -> (TrainConfig field, the field's value when the flag is given)
_SWITCHES = {"no_reg": ("reg", False), "no_save_buffer": ("save_buffer", False), "share_params": ("share_params", True),
             "no_critic_perturbation": ("critic_perturbation", False)}
#: flags that may go with --resume: they change how the run is driven, not what it trains
_RUNTIME_FLAGS = {"resume", "json", "threads", "no_progress", "func", "episodes", "test_episodes"}


def _given_flags(args: argparse.Namespace) -> set[str]:
    """The destinations of the flags given on the command line (not their defaults)."""
    argv = getattr(args, "_argv", None)
    if argv is not None and "train" in argv:
        sub = argparse.ArgumentParser(add_help=False).add_subparsers()
        register(sub, "train")
        parser = sub.choices["train"]
        for action in parser._actions:
            action.default = argparse.SUPPRESS
        ns, _ = parser.parse_known_args(argv[argv.index("train") + 1:])
        return set(vars(ns)) - {"func"}
    # Called without the command line: a value other than the parser's default counts as given.
    d = _Defaults()
    given = {flag for flag, field in _FIELDS.items() if getattr(args, flag) != getattr(d, field)}
    given |= {flag for flag in _SWITCHES if getattr(args, flag)}
    return given | ({"out"} if args.out is not None else set())


def resumed_config(args: argparse.Namespace, run_dir: Path) -> TrainConfig:
    """The config of ``--resume RUN_DIR``: the run's own, with ``--episodes N`` extending it.

    Any other flag that would change the run is refused in one line naming it (giving the run's own
    value is accepted).
    """
    saved = TrainConfig.from_json(run_dir / "config.json")
    for flag in sorted(_given_flags(args) - _RUNTIME_FLAGS):
        name = "--" + flag.replace("_", "-")
        if flag == "out":
            if Path(args.out).resolve() != run_dir.resolve():
                raise ValueError(f"--out cannot go with --resume: the run's directory is {run_dir}")
            continue
        field, value = _SWITCHES[flag] if flag in _SWITCHES else (_FIELDS.get(flag, flag), getattr(args, flag))
        if not hasattr(saved, field) or getattr(saved, field) != value:
            have = getattr(saved, field, None)
            raise ValueError(f"--resume {run_dir}: {name} cannot change a run (the run's {field} is {have!r}); "
                             "only --episodes may be given, to extend it")
    if "episodes" in _given_flags(args):
        return saved.replace(episodes=args.episodes)
    return saved


def _run(args: argparse.Namespace) -> int:
    if args.resume is not None:
        run_dir = Path(args.resume)
        if not (run_dir / "config.json").is_file():
            raise ValueError(f"--resume {run_dir} is not a training run (no config.json)")
        config = resumed_config(args, run_dir)
        resume = True
    else:
        config = config_from_args(args)
        run_dir = Path(args.out or f"runs/{config.algo}-{config.scenario}-s{config.seed}")
        resume = False
    if args.threads < 1:
        raise ValueError(f"--threads must be an integer >= 1; got {args.threads}")
    from torchrl_mgspa.cli.limits import check

    check("train", args)  # the upper bounds (TrainConfig checked the rest), before any allocation
    if args.test_episodes < 0:
        raise ValueError(f"--test-episodes must be an integer >= 0; got {args.test_episodes}")
    from torchrl_mgspa.cli.paths import check_dir

    check_dir("--resume" if resume else "--out", run_dir)  # before the training stack is imported
    # Everything above is cheap and validated; only now pay for importing the training stack.
    import torch

    from torchrl_mgspa.training.trainer import Trainer, TrainingStopped

    torch.set_num_threads(args.threads)

    trainer = None
    try:
        trainer = Trainer(config, run_dir, progress=not (args.no_progress or args.json), resume=resume)
        if trainer.restarted:
            print(f"mgspa: note: {run_dir} has no checkpoint (it was stopped before its first one): "
                  "training it from its start", file=sys.stderr)
        summary = trainer.run()
    except TrainingStopped as err:
        print(f"mgspa: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        left = trainer._last_checkpoint_text() if trainer is not None else "nothing was trained"
        print(f"mgspa: interrupted; {left}", file=sys.stderr)
        return 130
    if summary.get("status") == "interrupted":
        if args.json:
            print(json.dumps(summary))
        print(f"mgspa: stopped by {summary['signal']} after {summary['episodes']} episodes ({summary['frames']} frames, "
              f"{summary['update_rounds']} update rounds); checkpoint {summary['checkpoint']} saved; continue with: "
              f"mgspa train --resume {summary['out_dir']}", file=sys.stderr)
        return 130 if summary["signal"] == "SIGINT" else 143
    for w in summary.get("warnings", []):
        print(f"mgspa: warning: {w}", file=sys.stderr)
    if args.test_episodes:
        from torchrl_mgspa.evaluation.comparison import compare_to_untrained

        summary["test"] = compare_to_untrained(run_dir, episodes=args.test_episodes,
                                               progress=not (args.no_progress or args.json) and sys.stderr.isatty())
        from torchrl_mgspa.training.checkpoint import atomic_write_text

        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
    return 0


def print_summary(summary: dict) -> None:
    """The text summary of ``mgspa train`` (per team; opposing teams are never averaged together)."""
    print(f"trained {summary['algo']} on {summary['scenario']}: {summary['episodes']} episodes, "
          f"{summary['frames']} frames, {summary['update_rounds']} update rounds in {summary['wall_seconds']:.1f} s")
    st = summary.get("team_reward") or {}
    if st.get("last_mean"):
        print(f"training episodes (exploring{', under the state adversaries' if summary['algo'] == 'rmaac' else ''}), "
              f"team reward, mean of the last {st['last_k']} episodes:")
        for g, v in st["last_mean"].items():
            best = (st.get("best") or {}).get(g)
            print(f"  team {g}: {v:.3f}" + (f" (best episode {best:.3f})" if best is not None else ""))
    if summary.get("test"):
        from torchrl_mgspa.evaluation.comparison import format_comparison

        for line in format_comparison(summary["test"]):
            print(line)
    print(f"config:     {summary['config']}")
    print(f"checkpoint: {summary['checkpoint']}")
    print(f"MCAP log:   {summary['log']}  (inspect with: mgspa inspect {summary['out_dir']})")
