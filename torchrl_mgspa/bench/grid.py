"""The benchmark grid: which runs are trained, under which test conditions each is evaluated.

A grid is a list of :class:`Job` s in two stages: every training job first, then every evaluation
job. An evaluation job lists the training jobs it needs (its own run and, for the paper's
"optimal" attack and f3/f6, the RMAAC-linear run of the same scenario and seed, whose state
adversaries attack every algorithm, as the paper does).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ALGO_VARIANTS", "CONDITIONS", "Condition", "Job", "PROFILES", "Profile", "SCENARIOS", "build_grid",
    "parse_list",
]

#: The paper's four methods: RM1 (RMAAC, linear f1), RM2 (RMAAC, Gaussian f2), MA, M3.
ALGO_VARIANTS: dict[str, dict[str, Any]] = {
    "rmaac-linear": {"algo": "rmaac", "perturbation": "linear"},
    "rmaac-gaussian": {"algo": "rmaac", "perturbation": "gaussian"},
    "maddpg": {"algo": "maddpg"},
    "m3ddpg": {"algo": "m3ddpg"},
}
#: The paper's RMAAC scenarios (REFERENCE.md §4).
SCENARIOS = ("cc", "cn", "pd", "ka", "pp", "pp+")
#: The attacking run of the paper's "optimal" perturbation.
ATTACKER_VARIANT = "rmaac-linear"
EPSILONS = (0.01, 0.05, 0.1, 0.5, 1.0, 2.0)
SIGMAS = (0.001, 0.05, 0.1, 0.5, 1.0, 2.0, 3.0)


@dataclass(frozen=True)
class Condition:
    """One test condition: an ``evaluate`` attack with its ε/σ.

    ``uses_attacker``: the attack needs the RMAAC-linear run's state adversaries (``adversary_from``).
    """

    name: str
    attack: str
    epsilon: float | None = None
    sigma: float | None = None
    uses_attacker: bool = False
    family: str = "paper"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _conditions() -> dict[str, Condition]:
    c = [
        Condition("clean", "none"),
        Condition("random", "random", sigma=1.0),  # the paper's randomly perturbed env, also f5 = s + N(0, 1)
        Condition("trained", "trained", uses_attacker=True),
        *[Condition(f"eps={e:g}", "trained", epsilon=e, uses_attacker=True, family="eps") for e in EPSILONS],
        *[Condition(f"sigma={s:g}", "fixed-gaussian", sigma=s, family="sigma") for s in SIGMAS],
        Condition("f3", "non-optimal", uses_attacker=True, family="format"),
        Condition("f4", "uniform", family="format"),
        Condition("f6", "laplace", uses_attacker=True, family="format"),
        Condition("best-response", "best-response", family="worst-case"),
        Condition("critic", "critic", family="worst-case"),
        Condition("mad", "mad", family="worst-case"),
    ]
    return {x.name: x for x in c}


CONDITIONS: dict[str, Condition] = _conditions()


@dataclass(frozen=True)
class Profile:
    """A named grid size.

    Args:
        name: ``quick`` or ``paper``.
        scenarios / algos / seeds: default grid axes.
        train: TrainConfig overrides of every training run.
        eval_episodes: test episodes per condition.
        conditions: test conditions (names of :data:`CONDITIONS`).
        best_response: :class:`~torchrl_mgspa.evaluation.attacks.BestResponseOptions` overrides.
        history: h of the history ablation (RMAAC-linear trained with ``history=h`` beside h = 1);
            0 disables it.
        history_conditions: conditions of the history ablation's evaluations.
    """

    name: str
    scenarios: tuple[str, ...]
    algos: tuple[str, ...]
    seeds: int
    train: Mapping[str, Any]
    eval_episodes: int
    conditions: tuple[str, ...]
    best_response: Mapping[str, Any] = field(default_factory=dict)
    history: int = 4
    history_conditions: tuple[str, ...] = ("clean", "trained")


PROFILES: dict[str, Profile] = {
    # Minutes on a 2-core CPU: toy training (not converged), a subset of conditions, one seed.
    "quick": Profile(
        name="quick",
        scenarios=("cn", "pd"),
        algos=tuple(ALGO_VARIANTS),
        seeds=1,
        train={"episodes": 60, "warmup_frames": 250, "batch_size": 128, "iterations": 2, "frames_per_update": 50,
               "buffer_size": 20_000, "save_buffer": False, "checkpoint_every": 0},
        eval_episodes=20,
        conditions=("clean", "random", "trained", "eps=0.1", "eps=1", "sigma=0.5", "f3", "f4", "f6",
                    "best-response", "critic", "mad"),
        best_response={"max_episodes": 40, "episodes_per_round": 4, "updates_per_round": 10, "batch_size": 128,
                       "buffer_size": 20_000, "window": 2, "min_rounds": 4},
        history=4,
    ),
    # The paper's protocol (Table tab_para defaults, 10k episodes, 400 test episodes, every condition).
    "paper": Profile(
        name="paper",
        scenarios=SCENARIOS,
        algos=tuple(ALGO_VARIANTS),
        seeds=5,
        train={"episodes": 10_000, "save_buffer": False},
        eval_episodes=400,
        conditions=tuple(CONDITIONS),
        best_response={},
        history=4,
    ),
}


@dataclass
class Job:
    """One unit of work. ``kind`` is ``"train"`` or ``"eval"``; ``needs`` are ids of training jobs."""

    id: str
    kind: str
    scenario: str
    variant: str
    seed: int
    run_dir: str
    train: dict[str, Any] = field(default_factory=dict)
    condition: dict[str, Any] | None = None
    episodes: int | None = None
    adversary_from: str | None = None
    attack_options: dict[str, Any] | None = None
    log: str | None = None
    needs: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Job:
        return cls(**dict(data))


def parse_list(text: str | Iterable[str] | None, allowed: Iterable[str], name: str) -> tuple[str, ...] | None:
    """``"a,b"`` -> ``("a", "b")``, each checked against ``allowed`` (ValueError naming ``name``)."""
    if text is None:
        return None
    items = [x.strip() for x in (text.split(",") if isinstance(text, str) else text) if x.strip()]
    allowed = tuple(allowed)
    bad = [x for x in items if x not in allowed]
    if bad or not items:
        raise ValueError(f"{name} must be a comma-separated list of {', '.join(allowed)}; got {text!r}")
    return tuple(dict.fromkeys(items))


def _train_id(scenario: str, variant: str, seed: int) -> str:
    return f"train__{scenario}__{variant}__s{seed}"


def build_grid(
    profile: Profile,
    out_dir: str | Path,
    *,
    scenarios: Iterable[str] | None = None,
    algos: Iterable[str] | None = None,
    seeds: int | None = None,
    conditions: Iterable[str] | None = None,
    train_overrides: Mapping[str, Any] | None = None,
    eval_episodes: int | None = None,
    history: int | None = None,
    best_response: Mapping[str, Any] | None = None,
) -> list[Job]:
    """Every job of a profile (training jobs first), with overrides of its axes.

    The "optimal" attack (``trained``, the ε sweep, f3, f6) of every algorithm uses the state
    adversaries of the RMAAC-linear run of the same scenario and seed: that run is trained even if
    ``algos`` leaves it out (it is then an attacker only, not reported as a method).
    """
    from torchrl_mgspa.envs.scenarios import resolve_scenario

    out = Path(out_dir)
    scenarios = tuple(scenarios or profile.scenarios)
    for s in scenarios:
        resolve_scenario(s)  # ValueError naming the allowed scenarios
    algos = tuple(algos or profile.algos)
    parse_list(list(algos), ALGO_VARIANTS, "algos")
    seeds = profile.seeds if seeds is None else seeds
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be an integer >= 1; got {seeds!r}")
    conds = tuple(conditions or profile.conditions)
    parse_list(list(conds), CONDITIONS, "conditions")
    episodes = profile.eval_episodes if eval_episodes is None else eval_episodes
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"eval_episodes must be an integer >= 1; got {episodes!r}")
    h = profile.history if history is None else history
    if isinstance(h, bool) or not isinstance(h, int) or h < 0 or h == 1:
        raise ValueError(f"history must be 0 (no ablation) or an integer >= 2; got {h!r}")
    train_cfg = {**profile.train, **dict(train_overrides or {})}
    br_options = {**profile.best_response, **dict(best_response or {})}
    if br_options:
        from torchrl_mgspa.evaluation.attacks import BestResponseOptions

        BestResponseOptions(**br_options)  # ValueError now rather than in every job
    needs_attacker = any(CONDITIONS[c].uses_attacker for c in conds)

    train_jobs: dict[str, Job] = {}
    eval_jobs: dict[str, Job] = {}

    def train_job(scenario: str, variant: str, seed: int, extra: Mapping[str, Any] | None = None) -> Job:
        jid = _train_id(scenario, variant, seed)
        if jid not in train_jobs:
            cfg = {**ALGO_VARIANTS[variant.split("@")[0]], **train_cfg, **dict(extra or {}),
                   "scenario": scenario, "seed": seed}
            train_jobs[jid] = Job(id=jid, kind="train", scenario=scenario, variant=variant, seed=seed,
                                  run_dir=str(out / "runs" / scenario / f"{variant}-s{seed}"), train=cfg)
        return train_jobs[jid]

    def eval_job(run: Job, cond_name: str, attacker: Job | None) -> None:
        cond = CONDITIONS[cond_name]
        needs = [run.id]
        adversary_from = None
        if cond.uses_attacker:
            # RMAAC-linear runs are attacked by their own adversaries; every other run by them too.
            if attacker is not None and attacker.id != run.id:
                needs.append(attacker.id)
                adversary_from = attacker.run_dir
        options = dict(br_options) if cond.attack == "best-response" and br_options else None
        safe = cond_name.replace("=", "")
        jid = f"eval__{run.scenario}__{run.variant}__s{run.seed}__{safe}"
        eval_jobs[jid] = Job(
            id=jid, kind="eval", scenario=run.scenario,
            variant=run.variant, seed=run.seed, run_dir=run.run_dir, condition=cond.to_dict(), episodes=episodes,
            adversary_from=adversary_from, attack_options=options,
            log=str(Path(run.run_dir) / "eval" / f"{safe}.mcap"), needs=needs)

    for scenario in scenarios:
        for seed in range(seeds):
            attacker = train_job(scenario, ATTACKER_VARIANT, seed) if needs_attacker or ATTACKER_VARIANT in algos else None
            for variant in algos:
                run = train_job(scenario, variant, seed)
                for c in conds:
                    eval_job(run, c, attacker)
            if h:
                hist = train_job(scenario, f"{ATTACKER_VARIANT}@h{h}", seed, {"history": h})
                base = train_job(scenario, ATTACKER_VARIANT, seed)
                for c in profile.history_conditions:
                    if CONDITIONS[c].attack in ("critic", "mad"):
                        continue  # the PGD attacks support Markov policies only
                    # Each run of the ablation under its OWN trained state adversaries (h = 4 and h = 1 alike).
                    eval_job(base, c, base)
                    eval_job(hist, c, hist)
    return list(train_jobs.values()) + list(eval_jobs.values())
