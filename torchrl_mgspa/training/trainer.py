"""The training loop of ``mgspa train``: one update round, top to bottom, in :meth:`Trainer._update_round`.

Collection: a torchrl :class:`~torchrl.collectors.Collector` gathers exactly one episode per env per
batch (``reset_at_each_iter``), so every batch boundary is an episode boundary. That makes episode
bookkeeping trivial and a checkpoint taken between batches resumable bit for bit: the only state
outside the checkpoint would be a half-played episode, and there never is one.

Updates follow the paper's Algorithm "RMAAC with deterministic policies" with its public code's
schedule (:func:`~torchrl_mgspa.training.schedule.update_rounds_due`): the first round when the
warm-up of ``warmup_frames`` ends, then one every ``frames_per_update`` env frames, with no catch-up
for the warm-up's frames. A round is one replay minibatch, one critic step, then ``iterations`` actor
(and state-adversary) steps on that minibatch, then the soft target update.

Runs with state adversaries also probe them about a hundred times per run on a fixed set of true
observations (:mod:`~torchrl_mgspa.training.diagnostics`) and log |b|/ε and the share of b's signs
that flipped since the previous probe on ``/train/state_adversary``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_mgspa.loggers.stats import LAST_K, team_reward_stats
from torchrl_mgspa.training.build import Components, build_components, make_buffer, make_collector, stored_aliases
from torchrl_mgspa.training.checkpoint import (
    CHECKPOINT_FORMAT,
    _fsync_dir,
    atomic_torch_save,
    atomic_write_text,
    capture_rng,
    check_finite,
    dump_buffer,
    load_buffer,
    load_checkpoint,
    restore_rng,
    write_checkpoint,
)
from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.diagnostics import probe_state_adversaries
from torchrl_mgspa.training.malloc import tune_malloc
from torchrl_mgspa.training.schedule import update_rounds_due

__all__ = ["NonFiniteError", "Trainer", "TrainingStopped", "train"]

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
#: replay-buffer generations are ``buffer-G`` directories; the checkpoint names the one it belongs to
BUFFER_DIR = "buffer"
BUFFER_PREFIX = "buffer-"
SUMMARY_FILE = "summary.json"
#: held (fcntl.flock) by the process training in the run directory, for the run's life
LOCK_FILE = ".lock"
#: config fields that ``--resume`` may change: a larger ``episodes`` extends the run
RESUMABLE_CHANGES = ("episodes",)
#: Optimiser keys that checkpoints of earlier releases used: the state adversaries' optimiser was
#: "adversary", which reads as MPE's own group of that name. A run started before the rename resumes.
_OPTIMIZER_RENAMED = {"adversary": "state_adversary"}
#: true observations per group in the state-adversary probe set
PROBE_ROWS = 1024
#: the topic of the state-adversary probes
PROBE_TOPIC = "/train/state_adversary"


class NonFiniteError(RuntimeError):
    """A loss or gradient became NaN/inf; raised before the corrupted step is applied."""


class TrainingStopped(RuntimeError):
    """Training stopped early for a reason the user must see (non-finite loss, disk full, ...)."""


def run_contents(directory: Path) -> list[str]:
    """What in ``directory`` belongs to a run or a log (a run's files, buffers, MCAP logs, evals)."""
    try:
        entries = sorted(e.name for e in Path(directory).iterdir())
    except OSError:
        return []
    keep = (CONFIG_FILE, CHECKPOINT_FILE, SUMMARY_FILE, BUFFER_DIR, "adversary_snapshots", "eval")
    return [n for n in entries if n in keep or n.endswith(".mcap") or n.startswith(BUFFER_PREFIX)]


def _env_rngs(env) -> list[Any]:
    """numpy Generators of the mpe2 envs under ``env`` (VMAS draws from torch's global RNG)."""
    from torchrl.envs import TransformedEnv
    from torchrl.envs.batched_envs import BatchedEnvBase

    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    # MPE2VecEnv (make_env's mpe2 batch) lists its copies' generators itself; read the method from
    # the class so that no env's attribute forwarding is involved.
    own = getattr(type(base), "np_random_generators", None)
    if own is not None:
        return list(own(base))
    if isinstance(base, BatchedEnvBase):
        # SerialEnv keeps its sub-envs in _envs; read it from __dict__: attribute lookup on a SerialEnv
        # that is closed (after the collector's shutdown) or not started yet recurses without end.
        envs = base.__dict__.get("_envs") or []
    else:
        envs = [base]
    gens = []
    for e in envs:
        while hasattr(e, "base_env"):
            e = e.base_env
        pz = getattr(e, "_env", None)
        unwrapped = getattr(pz, "unwrapped", None)
        gen = getattr(unwrapped, "np_random", None)
        if gen is not None:
            gens.append(gen)
    return gens


class Trainer:
    """Runs (or resumes) one training run into ``out_dir``.

    Args:
        config: the run's :class:`TrainConfig`.
        out_dir: run directory: ``config.json``, ``checkpoint.pt``, ``buffer/``, ``log*.mcap``,
            ``summary.json``.

    Keyword Args:
        progress: show a tqdm progress bar with the recent mean episode reward.
        resume: continue the run found in ``out_dir`` (its config must equal ``config``).

    Examples:
        >>> cfg = TrainConfig(algo="maddpg", scenario="cn", episodes=4, warmup_frames=50,
        ...                   batch_size=32)  # doctest: +SKIP
        >>> summary = Trainer(cfg, "/tmp/run").run()  # doctest: +SKIP
    """

    def __init__(self, config: TrainConfig, out_dir: str | os.PathLike, *, progress: bool = False,
                 resume: bool = False) -> None:
        self.config = config
        self.out_dir = Path(out_dir)
        self.progress = progress
        self.resume = resume
        self.frames = 0
        self.episodes = 0
        self.rounds = 0
        # The state-adversary probe: fixed true observations (filled from the first batches) and the
        # signs of b at the previous probe.
        self._probe_states: dict[str, torch.Tensor] = {}
        self._probe_signs: dict[str, torch.Tensor] | None = None
        self.recent: deque[float] = deque(maxlen=100)
        self.best_reward = -math.inf
        # per team, for the progress bar (opposing teams are never averaged together)
        self._recent_team: dict[str, deque[float]] = {}
        self._t0 = time.monotonic()
        #: the buffer generation of the last checkpoint, and that checkpoint's episode count
        self._buffer_gen = 0
        self._last_checkpoint: int | None = None
        #: a resumed run without a checkpoint (killed before its first one) starts again from its start
        self.restarted = False
        self._lock_fd: int | None = None
        self._prepare_out_dir()
        try:
            # A resumed run's config and checkpoint are checked before anything is built.
            ckpt = self._read_checkpoint() if resume else None
            self.parts: Components = build_components(config)
            # Without state perturbation the true observations are copies: stored once (stored_aliases).
            self.buffer = make_buffer(config, aliases=stored_aliases(self.parts.env, self._stored_key_list()))
            if ckpt is not None:
                self._load(ckpt)
                if TrainConfig.from_dict(ckpt["config"]) != config:  # extended: --resume RUN --episodes N
                    self._write_config()
            else:
                if resume:
                    self._clear_unsaved_run()
                self._write_config()
            self.logger = self._open_logger()
        except OSError as err:
            self._release_lock()
            raise ValueError(f"cannot write to {self.out_dir} ({err.strerror or err}); "
                             f"{self._last_checkpoint_text()}") from None
        except BaseException:
            self._release_lock()
            raise

    # ------------------------------------------------------------------ set-up
    def _prepare_out_dir(self) -> None:
        flag = "--resume" if self.resume else "--out"
        if self.resume and not (self.out_dir / CONFIG_FILE).is_file():
            raise ValueError(f"--resume {self.out_dir} is not a training run (no {CONFIG_FILE})")
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / ".write_test"
            probe.write_text("ok")
            probe.unlink()
        except OSError as err:
            raise ValueError(f"{flag} {self.out_dir} is not writable: {err.strerror or err}") from None
        self._acquire_lock(flag)
        if not self.resume:
            held = run_contents(self.out_dir)
            if held:
                self._release_lock()
                raise ValueError(f"--out {self.out_dir} already holds a run; use --resume {self.out_dir} to "
                                 f"continue it, or another --out (it holds {', '.join(held[:4])})")

    def _acquire_lock(self, flag: str) -> None:
        """One training process per run directory: an exclusive ``flock`` on ``RUN/.lock`` until the
        run ends (the kernel drops it when the process dies, so a killed run leaves no stale lock)."""
        import fcntl

        path = self.out_dir / LOCK_FILE
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise ValueError(f"{flag} {self.out_dir} is not writable: {err.strerror or err}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                pid = os.read(fd, 32).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise ValueError(f"{flag} {self.out_dir} is in use by another training process (pid {pid}); "
                             "one run per directory") from None
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError:
            pass  # the lock is what matters; the pid is only for the message
        self._lock_fd = fd

    def _release_lock(self) -> None:
        fd, self._lock_fd = getattr(self, "_lock_fd", None), None
        if fd is not None:
            try:
                os.close(fd)  # closing the descriptor releases the flock
            except OSError:
                pass

    def __del__(self) -> None:
        # At interpreter exit the os module may be torn down before this runs; the kernel drops the
        # lock with the process anyway, so nothing is left to release then.
        try:
            self._release_lock()
        except (AttributeError, TypeError):
            pass

    def _write_config(self) -> None:
        tmp = self.out_dir / f".{CONFIG_FILE}.tmp"
        self.config.to_json(tmp)
        os.replace(tmp, self.out_dir / CONFIG_FILE)

    def _clear_unsaved_run(self) -> None:
        """A run killed before its first checkpoint: what it wrote holds nothing a resume can use
        (its episodes will be played again from the start), so it is removed."""
        for name in run_contents(self.out_dir):
            if name == CONFIG_FILE:
                continue
            path = self.out_dir / name
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
        self.restarted = True

    def _last_checkpoint_text(self) -> str:
        """Which checkpoint a stopped run leaves, for its one-line message."""
        path = self.out_dir / CHECKPOINT_FILE
        if self._last_checkpoint is None:
            if path.exists():
                return f"{path} is left as it was"
            return "no checkpoint was written"
        return f"the last checkpoint {path} (episode {self._last_checkpoint}) is intact"

    def _open_logger(self):
        from torchrl_mgspa.loggers import MCAPLogger
        from torchrl_mgspa.training.resume import trim_log_to

        if self.resume and self._log_state is not None:
            # Episodes logged after the checkpoint will be played again: drop them so every episode is
            # in the log exactly once (the reader joins the segments into one run). The checkpoint
            # names its segment relative to the run directory, so a copied run touches only itself.
            trim_log_to(self.out_dir / Path(self._log_state["path"]).name, self._log_state["counts"])
        logger = MCAPLogger(self.out_dir.name, self.out_dir.parent)
        logger.log_config(self.config.to_dict())
        return logger

    # ------------------------------------------------------------------ checkpoint
    def state_dict(self) -> dict[str, Any]:
        p = self.parts
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.to_dict(),
            "counters": {"frames": self.frames, "episodes": self.episodes, "rounds": self.rounds,
                         "best_reward": self.best_reward, "recent": list(self.recent)},
            "probe": {"states": dict(self._probe_states), "signs": self._probe_signs},
            "loss": p.loss.state_dict(),
            "exploration": {g: m.state_dict() for g, m in p.exploration.items()},
            "optimizers": {k: o.state_dict() for k, o in p.optimizers.items()},
            "rng": capture_rng(),
            "env_rng": [g.bit_generator.state for g in _env_rngs(p.env)],
            "transform_rng": self._transform_rng_state(),
            "log": self._log_checkpoint_state(),
            "buffer": None,  # save_checkpoint names the buffer generation written with it
        }

    def _log_checkpoint_state(self) -> dict[str, Any] | None:
        if getattr(self, "logger", None) is None:
            return None
        state = dict(self.logger._checkpoint_state())
        state["path"] = Path(state["path"]).name  # relative to the run directory
        return state

    def _transforms(self):
        from torchrl_mgspa.transforms import StatePerturbation

        t = getattr(self.parts.env, "transform", None)
        items = list(t) if t is not None and hasattr(t, "__iter__") else ([t] if t is not None else [])
        return [x for x in items if isinstance(x, StatePerturbation)]

    def _transform_rng_state(self) -> list[Any]:
        return [t._generator.get_state() if getattr(t, "_generator", None) is not None else None
                for t in self._transforms()]

    def save_checkpoint(self) -> None:
        """Writes a new buffer generation, then the checkpoint naming it, each atomically; older
        generations are removed only once the checkpoint is written, so the previous pair survives
        any crash in between."""
        self.logger.flush()
        state = self.state_dict()
        new_dir = None
        gen = self._buffer_gen
        if self.config.save_buffer:
            gen += 1
            name = f"{BUFFER_PREFIX}{gen}"
            tmp, new_dir = self.out_dir / f".{name}.tmp", self.out_dir / name
            for stale in (tmp, new_dir):  # left by a save that was killed before its checkpoint
                if stale.exists():
                    shutil.rmtree(stale)
            meta = dump_buffer(self.buffer, tmp)
            os.replace(tmp, new_dir)
            _fsync_dir(self.out_dir)
            state["buffer"] = {"dir": name, "generation": gen, **meta}
        try:
            write_checkpoint(state, self.out_dir / CHECKPOINT_FILE)
        except BaseException:
            if new_dir is not None:
                shutil.rmtree(new_dir, ignore_errors=True)  # named by no checkpoint
            raise
        self._buffer_gen = gen
        self._last_checkpoint = self.episodes
        self._remove_stale_buffers(keep=new_dir.name if new_dir is not None else None)

    def _remove_stale_buffers(self, keep: str | None) -> None:
        for path in self.out_dir.iterdir():
            n = path.name
            stale = n == BUFFER_DIR or n.startswith(BUFFER_PREFIX) or (n.startswith(f".{BUFFER_PREFIX}") and n.endswith(".tmp"))
            if stale and n != keep and path.is_dir():
                shutil.rmtree(path, ignore_errors=True)

    def _read_checkpoint(self) -> dict[str, Any] | None:
        """The checkpoint to resume from (None: the run was killed before its first checkpoint).

        ``self.config`` may differ from the run's only in :data:`RESUMABLE_CHANGES`: a larger
        ``episodes`` extends the run.
        """
        saved = TrainConfig.from_json(self.out_dir / CONFIG_FILE)
        mine = self.config.to_dict()
        diff = {k: (v, mine.get(k)) for k, v in saved.to_dict().items()
                if mine.get(k) != v and k not in RESUMABLE_CHANGES}
        if diff:
            raise ValueError(f"--resume {self.out_dir}: the run was started with a different config {diff}")
        if not (self.out_dir / CHECKPOINT_FILE).exists():
            if self.config.episodes != saved.episodes:
                raise ValueError(f"--resume {self.out_dir}: the run has no checkpoint yet, so it cannot be "
                                 "extended; resume it without --episodes")
            return None
        ckpt = load_checkpoint(self.out_dir / CHECKPOINT_FILE,
                               expected={"algo": self.config.algo, "scenario": self.config.scenario})
        # from_dict: a field added since the checkpoint was written takes its default
        if TrainConfig.from_dict(ckpt["config"]).replace(episodes=self.config.episodes) != self.config:
            raise ValueError(f"--resume {self.out_dir}: checkpoint.pt belongs to another run than config.json")
        done = ckpt["counters"]["episodes"]
        if done >= self.config.episodes:
            if self.config.episodes == saved.episodes and not self._summary_says_finished():
                return ckpt  # killed after its final checkpoint, before its summary: the resume closes it
            if self.config.episodes == saved.episodes:
                raise ValueError(f"--resume {self.out_dir}: the run is finished ({done} episodes); give "
                                 f"--episodes N with N > {done} to extend it")
            raise ValueError(f"--resume {self.out_dir}: --episodes {self.config.episodes} is not more than the "
                             f"{done} episodes the run has trained; give a larger --episodes to extend it")
        return ckpt

    def _summary_says_finished(self) -> bool:
        try:
            return json.loads((self.out_dir / SUMMARY_FILE).read_text()).get("status") == "finished"
        except (OSError, ValueError, AttributeError):
            return False

    def _load(self, ckpt: dict[str, Any]) -> None:
        p = self.parts
        check_finite(ckpt["loss"], f"checkpoint {self.out_dir / CHECKPOINT_FILE}")
        p.loss.load_state_dict(ckpt["loss"])
        for g, sd in ckpt["exploration"].items():
            p.exploration[g].load_state_dict(sd)
        for k, sd in ckpt["optimizers"].items():
            p.optimizers[_OPTIMIZER_RENAMED.get(k, k)].load_state_dict(sd)
        c = ckpt["counters"]
        self.frames, self.episodes, self.rounds = c["frames"], c["episodes"], c["rounds"]
        self.best_reward = c["best_reward"]
        self.recent.extend(c["recent"])
        probe = ckpt.get("probe") or {}
        self._probe_states = dict(probe.get("states") or {})
        self._probe_signs = probe.get("signs")
        if ckpt["buffer"] is not None:
            record = ckpt["buffer"]
            bdir = self.out_dir / Path(record["dir"]).name
            if not bdir.is_dir():
                raise ValueError(f"--resume {self.out_dir}: the checkpoint's replay buffer {bdir} is missing")
            should_hold = min(self.frames, self.config.buffer_size)
            if record["len"] != should_hold:
                raise ValueError(f"--resume {self.out_dir}: the checkpoint's replay buffer holds {record['len']} "
                                 f"transitions, its counters ({self.frames} frames) say {should_hold}; refused")
            load_buffer(self.buffer, bdir, expected=record)
            self._buffer_gen = int(record["generation"])
            self._remove_stale_buffers(keep=bdir.name)  # left by a save killed before its checkpoint
        elif self.config.save_buffer and self.frames:
            raise ValueError(f"--resume {self.out_dir}: the checkpoint names no replay buffer; refused")
        self._last_checkpoint = self.episodes
        self._rng_state = ckpt["rng"]
        self._env_rng_state = ckpt["env_rng"]
        self._transform_rng = ckpt["transform_rng"]
        self._log_state = ckpt["log"]

    _log_state: dict | None = None
    _rng_state: dict | None = None
    _env_rng_state: list | None = None
    _transform_rng: list | None = None

    def _restore_collection_rng(self) -> None:
        # Restored after the collector's own initial reset, so the next episode starts exactly where
        # the interrupted run's next episode would have.
        if self._rng_state is not None:
            restore_rng(self._rng_state)
        if self._env_rng_state is not None:
            for gen, st in zip(_env_rngs(self.parts.env), self._env_rng_state):
                gen.bit_generator.state = st
        if self._transform_rng is not None:
            for t, st in zip(self._transforms(), self._transform_rng):
                if st is not None:
                    t._generator.set_state(st)

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict[str, Any]:
        """Trains until ``config.episodes`` episodes; returns (and writes) the summary.

        Raises glibc's malloc thresholds for the process first (:func:`~torchrl_mgspa.training.malloc.tune_malloc`;
        set ``TORCHRL_MGSPA_NO_MALLOC_TUNING=1`` to leave malloc alone): it changes no result, only
        how fast freed activation memory is reused.

        A fresh run checkpoints its start, so a run killed before its first periodic checkpoint
        resumes from there. SIGINT (Ctrl-C) or SIGTERM ends training after the episodes being played:
        the run is checkpointed, ``summary.json`` written (``"status": "interrupted"``, ``"signal"``)
        and the summary returned; a second signal interrupts at once (the last checkpoint stays).
        """
        try:
            return self._run()
        finally:
            self._release_lock()

    def _run(self) -> dict[str, Any]:
        tune_malloc()
        cfg, p = self.config, self.parts
        frames_per_batch = cfg.max_steps * cfg.num_envs
        status = "finished"
        self._stop_signal: int | None = None
        handlers = self._install_stop_handlers()
        collector = bar = None
        try:
            collector = make_collector(p.env, p.policy, frames_per_batch=frames_per_batch, device=cfg.device)
            self._restore_collection_rng()
            if self._last_checkpoint is None:
                self.save_checkpoint()  # the run's start: what a resume of a run killed before episode 1 needs
            if self.progress:
                from tqdm import tqdm

                bar = tqdm(total=cfg.episodes, initial=self.episodes, unit="ep", dynamic_ncols=True)
            every = cfg.checkpoint_every
            # A resumed run that had trained all its episodes (killed before its summary) collects no
            # more: its final checkpoint, summary and log end are written as the uninterrupted run's.
            for batch in (collector if self.episodes < cfg.episodes else ()):
                # A signal that came while this batch was collected stops training after it: the
                # checkpoint must follow the batch whose random numbers were drawn.
                if self.episodes >= cfg.episodes:
                    break
                self._on_batch(batch)
                self._maybe_snapshot_adversaries()
                if bar is not None:
                    bar.update(cfg.num_envs)
                    if self._recent_team:
                        bar.set_postfix({g: f"{sum(q) / len(q):.2f}" for g, q in self._recent_team.items()})
                if every and self.episodes % every < cfg.num_envs and self.episodes < cfg.episodes:
                    self.save_checkpoint()
                if self.episodes >= cfg.episodes or self._stop_signal is not None:
                    break
            if self._stop_signal is not None and self.episodes < cfg.episodes:
                status = "interrupted"
            collector.shutdown()
            collector = None
            if bar is not None:
                bar.close()
                bar = None
            self.save_checkpoint()
            summary = self.summary()
            summary["status"] = status
            if status == "interrupted":
                summary["signal"] = signal.Signals(self._stop_signal).name
            self._restore_stop_handlers(handlers)
            self.logger.finish(status if status == "finished" else f"signal {summary['signal']}")
            # Last, and atomically: a finished summary.json is what marks the run finished, so a run
            # killed before it is closed by a resume (see _read_checkpoint).
            atomic_write_text(self.out_dir / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
            return summary
        except NonFiniteError as err:
            status = "non-finite"
            self._stop_with_checkpoint(str(err))
        except OSError as err:
            status = "io-error"
            raise TrainingStopped(f"stopped: cannot write to {self.out_dir} ({err.strerror or err}); "
                                  f"{self._last_checkpoint_text()}") from None
        finally:
            self._restore_stop_handlers(handlers)
            if collector is not None:
                collector.shutdown()
            if bar is not None:
                bar.close()
            if not self.logger.closed:  # only an abnormal end leaves the log open here
                try:
                    self.logger.finish(status=status if status != "finished" else "error")
                except (OSError, ValueError):
                    pass
        raise AssertionError("unreachable")  # pragma: no cover

    # ------------------------------------------------------------------ signals
    def _install_stop_handlers(self) -> dict[int, Any]:
        """SIGINT/SIGTERM set a flag the loop reads between batches (on top of the logger's own
        handlers, which would close the log mid-run); a second signal raises KeyboardInterrupt."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        prev = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            old = signal.getsignal(sig)
            if old == signal.SIG_IGN:
                continue  # e.g. SIGINT of a background job stays ignored
            prev[sig] = old
            signal.signal(sig, self._on_stop_signal)
        return prev

    def _restore_stop_handlers(self, prev: dict[int, Any]) -> None:
        for sig, old in list(prev.items()):
            if signal.getsignal(sig) == self._on_stop_signal:
                signal.signal(sig, old if old is not None else signal.SIG_DFL)
            del prev[sig]

    def _on_stop_signal(self, signum: int, frame: Any) -> None:
        if self._stop_signal is not None:
            raise KeyboardInterrupt
        self._stop_signal = signum

    def _maybe_snapshot_adversaries(self) -> None:
        """Saves the state adversaries ten times per run: f3 attacks with a non-optimal (earlier) one."""
        if not self.parts.adversaries:
            return
        every = max(1, self.config.episodes // 10)
        if self.episodes % every >= self.config.num_envs:
            return
        snap_dir = self.out_dir / "adversary_snapshots"
        snap_dir.mkdir(exist_ok=True)
        atomic_torch_save({g: a.state_dict() for g, a in self.parts.adversaries.items()},
                          snap_dir / f"ep{self.episodes}.pt")

    def _stop_with_checkpoint(self, why: str) -> None:
        # The offending step was never applied, so the current parameters are the last good ones.
        try:
            self.save_checkpoint()
        except OSError as err:
            raise TrainingStopped(f"stopped: {why}; the state could not be saved ({err.strerror or err}); "
                                  f"{self._last_checkpoint_text()}") from None
        raise TrainingStopped(f"stopped: {why}; the last good state is saved in {self.out_dir / CHECKPOINT_FILE}")

    def _on_batch(self, batch: TensorDictBase) -> None:
        cfg = self.config
        self.frames += batch.numel()
        self.buffer.extend(self._stored(batch.reshape(-1)))
        from torchrl_mgspa.loggers import episode_records_from_tensordict

        # (num_envs, T) on batched envs, (T,) on a single env: one episode per env either way, all
        # of a batch's records built in one pass.
        records = episode_records_from_tensordict(
            batch if batch.batch_dims == 2 else batch.unsqueeze(0), first_episode=self.episodes,
            frames=self.frames, groups=list(self.parts.specs), perturbation_norm=cfg.norm)
        # A vectorised batch's episodes all end together: one flush after the last keeps every one
        # of them crash-safe at a fraction of the cost (60 envs: 60 flushes -> 1).
        for rec in records[:-1]:
            self._log_episode(rec, flush=False)
        self._log_episode(records[-1])
        due = update_rounds_due(self.frames, warmup_frames=cfg.warmup_frames, frames_per_update=cfg.frames_per_update)
        while self.rounds < due:
            self._update_round()
        self._probe(batch)

    def _probe(self, batch: TensorDictBase) -> None:
        """Fills the probe set from the first batches; then, every hundredth of the run, logs a probe."""
        adversaries = self.parts.adversaries
        if not adversaries:
            return
        cfg = self.config
        due = self.episodes % max(1, cfg.episodes // 100) < cfg.num_envs or self.episodes >= cfg.episodes
        if any(self._probe_states.get(g) is None or self._probe_states[g].shape[0] < PROBE_ROWS for g in adversaries):
            rows = batch.reshape(-1)
            for g in adversaries:
                new = rows.get((g, "true_observation")).detach()
                have = self._probe_states.get(g)
                merged = new if have is None else torch.cat([have, new])
                self._probe_states[g] = merged[:PROBE_ROWS].clone()
            if any(self._probe_states[g].shape[0] < PROBE_ROWS for g in adversaries):
                return
            due = True  # the first probe as soon as the set is full: the baseline of the sign flips
        if not due:
            return
        record, self._probe_signs = probe_state_adversaries(adversaries, self._probe_states, self._probe_signs)
        self.logger.log_record(PROBE_TOPIC, {"episode": self.episodes, "frames": self.frames, "update": self.rounds,
                                             "groups": record})

    def _stored(self, transitions: TensorDictBase) -> TensorDictBase:
        """The part of collected transitions the buffer keeps: only what the loss reads (its
        ``in_keys``, plus the root done flags it falls back on). Smaller storage, and a cheaper extend
        and sample, than keeping every entry the env and the policy wrote."""
        keys = getattr(self, "_stored_keys", None)
        if keys is None:
            keys = self._stored_keys = self._stored_key_list()
        return transitions.select(*keys, strict=False)

    def _stored_key_list(self) -> list:
        return list(self.parts.loss.in_keys) + [("next", "done"), ("next", "terminated")]

    def _log_episode(self, rec: dict[str, Any], *, flush: bool = True) -> None:
        """Logs one episode record (of episode ``self.episodes``) and counts it."""
        self.logger.log_episode(rec, flush=flush)
        self.episodes += 1
        mean_team = sum(rec["team_reward"].values()) / len(rec["team_reward"])
        self.recent.append(mean_team)
        for g, v in rec["team_reward"].items():
            if v is not None:
                self._recent_team.setdefault(g, deque(maxlen=LAST_K)).append(v)
        self.best_reward = max(self.best_reward, mean_team)

    def _step(self, name: str, loss: torch.Tensor, params_of: str) -> float:
        """One optimiser step, refusing to apply a non-finite loss or gradient."""
        return self._joint_step(name, loss, (params_of,))[0]

    def _joint_step(self, name: str, loss: torch.Tensor, params_of: tuple[str, ...]) -> list[float]:
        """One backward, then one step of each optimiser in ``params_of`` (RMAAC's simultaneous
        actor and state-adversary update); no step is applied unless every gradient is finite."""
        if not torch.isfinite(loss):
            raise NonFiniteError(f"{name} is {loss.item()} at update round {self.rounds}")
        opts = [self.parts.optimizers[k] for k in params_of]
        for opt in opts:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.config.max_grad_norm if self.config.max_grad_norm > 0 else math.inf
        norms = []
        for key, opt in zip(params_of, opts):
            norm = torch.nn.utils.clip_grad_norm_([q for g in opt.param_groups for q in g["params"]], max_norm)
            if not torch.isfinite(norm):
                for o in opts:
                    o.zero_grad(set_to_none=True)
                raise NonFiniteError(f"the {key} gradient of {name} is {norm.item()} at update round {self.rounds}")
            norms.append(float(norm))
        for opt in opts:
            opt.step()
        return norms

    def _gradient_round(self, batch: TensorDictBase) -> tuple[dict[str, float], dict[str, float], Any]:
        """One critic step, then ``iterations`` actor (and state-adversary) steps on ``batch``, then the
        target update. Returns ``(losses, grad_norms, critic metadata)``."""
        cfg, loss = self.config, self.parts.loss
        grad_norms: dict[str, float] = {}
        losses: dict[str, float] = {}
        meta = None
        for _ in range(cfg.critic_steps):
            value, meta = loss.loss_value(batch)
            grad_norms["critic"] = self._step("loss_value", value, "critic")
            losses["loss_value"] = float(value.detach())
        has_adversary = "state_adversary" in self.parts.optimizers
        simultaneous = has_adversary and cfg.adversary_update == "simultaneous"
        # The critics stay fixed for the actor steps on this minibatch: their products with its
        # fixed entries are made once for the round (MultiGroupLoss.frozen_critic).
        with loss.frozen_critic(batch):
            for _ in range(cfg.iterations):
                if simultaneous:
                    actor, joint_meta = loss.loss_actor_and_adversary(batch, diagnostics=False)
                    grad_norms["actor"], grad_norms["state_adversary"] = self._joint_step(
                        "loss_actor", actor, ("actor", "state_adversary"))
                    losses["loss_actor"], losses["loss_adversary"] = float(actor.detach()), float(joint_meta["loss_adversary"])
                    continue
                actor, _ = loss.loss_actor(batch)
                grad_norms["actor"] = self._step("loss_actor", actor, "actor")
                losses["loss_actor"] = float(actor.detach())
                if has_adversary:
                    adv, _ = loss.loss_adversary(batch, diagnostics=False)
                    grad_norms["state_adversary"] = self._step("loss_adversary", adv, "state_adversary")
                    losses["loss_adversary"] = float(adv.detach())
        self.parts.updater.step()
        return losses, grad_norms, meta

    def _update_round(self) -> None:
        """A fresh replay minibatch, its :meth:`_gradient_round`, then the update record."""
        batch = self.buffer.sample()
        losses, grad_norms, meta = self._gradient_round(batch)
        self.rounds += 1
        from torchrl_mgspa.loggers import update_record

        critic_values = {}
        if isinstance(meta, dict):
            for g in self.parts.loss.groups:  # the per-group diagnostics of loss_value
                for k, v in meta.get(g, {}).items():
                    critic_values[f"{g}__{k}"] = float(v)  # identifier-like: a Foxglove path and a CSV column without "/"
        self.logger.log_update(update_record(
            update=self.rounds, frames=self.frames, losses=losses, critic_values=critic_values,
            grad_norms=grad_norms,
            learning_rates={k: o.param_groups[0]["lr"] for k, o in self.parts.optimizers.items()},
        ))

    def _team_stats(self) -> dict[str, Any]:
        """Per-team statistics of every training episode of the run (all log segments, so a resumed
        run counts its earlier episodes too): the same function and log as ``mgspa inspect``."""
        try:
            from torchrl_mgspa.loggers.reader import read_mcap

            self.logger.flush()
            episodes = read_mcap(self.out_dir).records("/train/episode")
            if len(episodes) == self.episodes:
                return team_reward_stats(r.get("team_reward", {}) for r in episodes)
        except (OSError, ValueError):
            pass
        # The log could not be read back whole: the episodes of this process only.
        st = team_reward_stats([])
        st.update(episodes=self.episodes, last_k=max((len(q) for q in self._recent_team.values()), default=0),
                  last_mean={g: sum(q) / len(q) for g, q in self._recent_team.items()}, final=None, best=None)
        return st

    def _warnings(self) -> list[str]:
        cfg = self.config
        if self.rounds == 0 and self.episodes > 0:
            return [f"0 update rounds: the policy is untrained. The first round comes when the warm-up of "
                    f"--warmup-frames {cfg.warmup_frames} frames ends, and this run collected {self.frames} "
                    f"({self.episodes} episodes of {cfg.max_steps} steps); train for at least "
                    f"{math.ceil(max(cfg.warmup_frames, 1) / cfg.max_steps)} episodes or lower --warmup-frames"]
        return []

    def summary(self) -> dict[str, Any]:
        """The run's summary; ``team_reward`` is per team (:func:`~torchrl_mgspa.loggers.stats.team_reward_stats`).
        ``recent_mean_reward``/``best_episode_reward`` average the teams together and are kept for scripts
        only: opposing teams' mean says nothing."""
        return {
            "algo": self.config.algo,
            "scenario": self.config.scenario,
            "seed": self.config.seed,
            "episodes": self.episodes,
            "frames": self.frames,
            "update_rounds": self.rounds,
            "team_reward": self._team_stats(),
            "warnings": self._warnings(),
            "recent_mean_reward": (sum(self.recent) / len(self.recent)) if self.recent else None,
            "best_episode_reward": self.best_reward if self.recent else None,
            "wall_seconds": round(time.monotonic() - self._t0, 3),
            "out_dir": str(self.out_dir),
            "config": str(self.out_dir / CONFIG_FILE),
            "checkpoint": str(self.out_dir / CHECKPOINT_FILE),
            "log": str(self.logger.path),
        }


def train(config: TrainConfig, out_dir: str | os.PathLike, *, progress: bool = False,
          resume: bool = False) -> dict[str, Any]:
    """Python entry point of ``mgspa train``: builds a :class:`Trainer` and runs it."""
    return Trainer(config, out_dir, progress=progress, resume=resume).run()
