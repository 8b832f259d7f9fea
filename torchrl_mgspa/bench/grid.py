"""The benchmark grid: which runs are trained, under which test conditions each is evaluated.

A grid is an ordered list of :class:`Job` s: training jobs, evaluation jobs and reference jobs
(untrained networks, uniform random actions, and on cn a hand-written go-to-landmark controller, each
tested clean on the same test seeds). An evaluation job lists the training jobs it needs (its own
run and, for the paper's "optimal" attacks, the RMAAC run of the same scenario and seed whose state
adversaries attack every method, as the paper does); the runner starts the first job of the list
whose needs are met, so the order is the order of the results.

The ``core`` profile orders its jobs in seed blocks (seeds 0-2 of every core cell, then the
ablations, then seeds 3-4): every finished block improves the whole table. Paths inside a job are
relative to the benchmark directory, so a store committed to a repository is continued from any
clone: trained networks go to ``weights/<scenario>/<method>-s<seed>/`` (``config.json`` +
``weights.pt``), which every evaluation reads; run directories (checkpoints, MCAP logs) go to
``runs/``, which a repository does not keep.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ALGO_VARIANTS", "CONDITIONS", "Condition", "Job", "METHODS", "PROFILES", "Profile", "REFERENCES", "SCENARIOS",
    "TEAM_GAMES", "build_grid", "parse_list",
]

#: The paper's four methods: RM1 (RMAAC, linear f1), RM2 (RMAAC, Gaussian f2), MA, M3.
ALGO_VARIANTS: dict[str, dict[str, Any]] = {
    "rmaac-linear": {"algo": "rmaac", "perturbation": "linear"},
    "rmaac-gaussian": {"algo": "rmaac", "perturbation": "gaussian"},
    "maddpg": {"algo": "maddpg"},
    "m3ddpg": {"algo": "m3ddpg"},
    # The ablation none of the anchors has: RMAAC whose critic is q(s, a), no b input (RM1-qsa).
    "rmaac-linear-qsa": {"algo": "rmaac", "perturbation": "linear", "critic_perturbation": False},
    # The control of RM2: MADDPG whose actors train on s + N(0, I), f2's noise without the state
    # adversaries' b (MA-noise). RM2's actions depend on the observation far less than MADDPG's
    # (benchmarks/sensitivity.py); this asks whether the noise alone does that.
    "maddpg-noise": {"algo": "maddpg", "observation_noise": 1.0},
}
#: The paper's four methods (the grid's default); the other variants are ablations.
METHODS = ("rmaac-linear", "rmaac-gaussian", "maddpg", "m3ddpg")
#: Reference policies tested clean beside every trained one (``go-to-landmark`` on cn only).
REFERENCES = ("untrained", "random-actions", "go-to-landmark")
#: The paper's RMAAC scenarios.
SCENARIOS = ("cc", "cn", "pd", "ka", "pp", "pp+")
#: The scenarios with more than one team (group): the ``opponents`` conditions run on these only
#: (tests/test_store.py checks it against the envs).
TEAM_GAMES = ("pd", "ka", "pp", "pp+")
#: The attacking run of the paper's "optimal" perturbation.
ATTACKER_VARIANT = "rmaac-linear"
EPSILONS = (0.01, 0.05, 0.1, 0.5, 1.0, 2.0)
SIGMAS = (0.001, 0.05, 0.1, 0.5, 1.0, 2.0, 3.0)


@dataclass(frozen=True)
class Condition:
    """One test condition: an ``evaluate`` attack with its ε/σ.

    ``uses_attacker``: the attack needs the state adversaries of the ``attacker`` run of the same
    scenario and seed (``adversary_from``; the paper's "optimally perturbed" environment).
    ``opponents``: a reference (:data:`REFERENCES`) whose networks of the same seed play every team but
    the tested one, each team in turn (``evaluate(opponents_from=, team=)``); team games only.
    """

    name: str
    attack: str
    epsilon: float | None = None
    sigma: float | None = None
    uses_attacker: bool = False
    family: str = "paper"
    attacker: str = "rmaac-linear"
    opponents: str | None = None

    def to_dict(self) -> dict[str, Any]:
        # The store compares a job's dict with the one its record was made from: a field added later is
        # left out while unset, so the jobs recorded before it keep matching.
        d = asdict(self)
        if d["opponents"] is None:
            del d["opponents"]
        return d


def _conditions() -> dict[str, Condition]:
    c = [
        Condition("clean", "none"),
        # The learning check of a team game: each trained team against the untrained networks of the
        # same seed. Both teams of a clean test learn at once, so their rewards can fall together.
        Condition("vs-untrained", "none", opponents="untrained", family="learning"),
        Condition("random", "random", sigma=1.0),  # the paper's randomly perturbed env, also f5 = s + N(0, 1)
        Condition("trained", "trained", uses_attacker=True),  # RM1's state adversaries, f1: s + b
        Condition("trained-f2", "trained-gaussian", uses_attacker=True, attacker="rmaac-gaussian"),  # RM2's, f2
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
        best_response_by_scenario: ``{scenario: overrides}`` on top of ``best_response`` (a scenario
            whose attack needs a larger budget to reach its plateau).
        history: h of the history ablation (RMAAC-linear trained with ``history=h`` beside h = 1);
            0 disables it.
        history_conditions: conditions of the history ablation's evaluations.
        history_seeds: seeds of the history ablation (``None``: all of the grid's).
        ablations: ``{variant: (scenarios, seeds)}``: extra methods on some cells, tested under
            ``conditions`` like the core methods.
        seed_blocks: the seeds of the core cells in order, block by block; the ablations follow the
            first block (``None``: one block of every seed, ablations last).
        references: add the reference jobs (:data:`REFERENCES`).
        eval_envs: test episodes played side by side (``evaluate(num_envs=)``).
    """

    name: str
    scenarios: tuple[str, ...]
    algos: tuple[str, ...]
    seeds: int
    train: Mapping[str, Any]
    eval_episodes: int
    conditions: tuple[str, ...]
    best_response: Mapping[str, Any] = field(default_factory=dict)
    best_response_by_scenario: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    history: int = 4
    history_conditions: tuple[str, ...] = ("clean", "trained")
    history_seeds: int | None = None
    ablations: Mapping[str, tuple[tuple[str, ...], int]] = field(default_factory=dict)
    seed_blocks: tuple[tuple[int, ...], ...] | None = None
    references: bool = False
    eval_envs: int = 1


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
    # Issue 17's grid: the paper's protocol on its five RMAAC scenarios, the four methods, five seeds,
    # four test conditions (clean, random N(0, I), the same seed's RMAAC state adversaries f1 and f2,
    # and the worst case of three attacks), the history and q(s, a) ablations and the references.
    "core": Profile(
        name="core",
        scenarios=("cc", "cn", "pd", "ka", "pp"),
        algos=METHODS,
        seeds=5,
        # No checkpoint until the end: a killed job restarts from scratch (exact), at most 10 min lost.
        train={"episodes": 10_000, "save_buffer": False, "checkpoint_every": 0},
        eval_episodes=400,
        conditions=("clean", "vs-untrained", "random", "trained", "trained-f2", "best-response", "critic", "mad"),
        # A fixed budget of 4,000 episodes (400 rounds of 10), the plateau rule held off until it is
        # spent: the rule stopped after 140-200 noisy episodes while longer training kept attacking
        # harder (docs/records/2026-12-19/br_budget_cc_s0.json), and 1,000 episodes were not a plateau
        # in the team games (ka RM1's adversary team -3.2 at 1,000, -9.3 at 4,000, -9.8 at 8,000; pp
        # M3's prey -15.1 at 1,000, -45.1 at 4,000, -69.6 at 8,000: the store's br_budget/ records).
        best_response={"max_episodes": 4000, "min_rounds": 400},
        # pp's prey keeps falling past 4,000 and levels off from 8,000: M3 s0 -45.1 at 4,000, then -69.6
        # to -74.5 from 8,000 to 24,000; RM2 s0 -8.8 at 4,000, -11.7 at 16,000 (the store's br_budget/).
        best_response_by_scenario={"pp": {"max_episodes": 8000, "min_rounds": 800}},
        history=4,
        history_conditions=("clean", "vs-untrained", "trained"),
        history_seeds=3,
        ablations={"rmaac-linear-qsa": (("cn", "pd"), 3), "maddpg-noise": (("cc", "cn", "pp"), 3)},
        seed_blocks=((0, 1, 2), (3, 4)),
        references=True,
        eval_envs=50,
    ),
}


@dataclass
class Job:
    """One unit of work. ``kind`` is ``"train"``, ``"eval"`` or ``"ref"``; ``needs`` are ids of training jobs.

    Paths (``run_dir``, ``weights``, ``adversary_from``, ``log``) are relative to the benchmark
    directory. ``weights`` is where a training job writes its networks and what an evaluation reads.
    """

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
    weights: str | None = None
    reference: str | None = None
    eval_envs: int = 1
    opponents_from: str | None = None

    def to_dict(self) -> dict[str, Any]:
        # Left out while unset, as in Condition.to_dict: the records made before the field existed match.
        d = asdict(self)
        if d["opponents_from"] is None:
            del d["opponents_from"]
        return d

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
    ablations: Mapping[str, tuple[tuple[str, ...], int]] | None = None,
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
    named_algos = algos is not None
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
    # The profile's options, its scenario's, then the caller's (e.g. --br-episodes), later ones winning.
    br_options = {s: {**profile.best_response, **dict(profile.best_response_by_scenario.get(s, {})),
                      **dict(best_response or {})} for s in scenarios}
    if any(br_options.values()):
        from torchrl_mgspa.evaluation.attacks import BestResponseOptions

        for opts in br_options.values():
            BestResponseOptions(**opts)  # ValueError now rather than in every job

    jobs: dict[str, Job] = {}  # insertion order = the order the runner starts them in

    def train_job(scenario: str, variant: str, seed: int, extra: Mapping[str, Any] | None = None) -> Job:
        jid = _train_id(scenario, variant, seed)
        if jid not in jobs:
            cfg = {**ALGO_VARIANTS[variant.split("@")[0]], **train_cfg, **dict(extra or {}),
                   "scenario": scenario, "seed": seed}
            jobs[jid] = Job(id=jid, kind="train", scenario=scenario, variant=variant, seed=seed,
                            run_dir=f"runs/{scenario}/{variant}-s{seed}", weights=f"weights/{scenario}/{variant}-s{seed}",
                            train=cfg)
        return jobs[jid]

    def eval_job(run: Job, cond_name: str, attackers: Mapping[str, Job] | None) -> None:
        cond = CONDITIONS[cond_name]
        needs = [run.id]
        adversary_from = opponents_from = None
        if cond.opponents is not None:
            if run.scenario not in TEAM_GAMES:
                return  # one team: it is the clean test
            # Opponents must read the observations the run reads: a history run plays untrained history networks.
            opp = reference_job(run.scenario, cond.opponents, run.seed, history=int(run.train.get("history", 1)))
            needs.append(opp.id)
            opponents_from = opp.weights
        if cond.uses_attacker and attackers is not None:
            attacker = attackers[cond.attacker]
            if attacker.id != run.id:
                # Every other method is attacked by the RMAAC run's state adversaries; that run by its own.
                needs.append(attacker.id)
                adversary_from = attacker.weights
        br = br_options[run.scenario]
        options = dict(br) if cond.attack == "best-response" and br else None
        safe = cond_name.replace("=", "")
        jid = f"eval__{run.scenario}__{run.variant}__s{run.seed}__{safe}"
        jobs[jid] = Job(
            id=jid, kind="eval", scenario=run.scenario,
            variant=run.variant, seed=run.seed, run_dir=run.run_dir, condition=cond.to_dict(), episodes=episodes,
            adversary_from=adversary_from, attack_options=options,
            log=f"{run.run_dir}/eval/{safe}.mcap", needs=needs, weights=run.weights, eval_envs=profile.eval_envs,
            opponents_from=opponents_from)

    def reference_job(scenario: str, ref: str, seed: int, *, history: int = 1) -> Job:
        variant = ref if history == 1 else f"{ref}@h{history}"  # the history ablation's own references
        jid = f"ref__{scenario}__{variant}__s{seed}"
        if jid not in jobs:
            cfg = {"algo": "maddpg", **train_cfg, "scenario": scenario, "seed": seed}
            if history != 1:
                cfg["history"] = history
            jobs[jid] = Job(id=jid, kind="ref", scenario=scenario, variant=variant, seed=seed,
                            run_dir=f"runs/{scenario}/{variant}-s{seed}", weights=f"weights/{scenario}/{variant}-s{seed}",
                            train=cfg, condition=CONDITIONS["clean"].to_dict(), episodes=episodes,
                            reference=ref, eval_envs=profile.eval_envs)
        return jobs[jid]

    def reference_jobs(scenario: str, seed: int) -> None:
        for ref in REFERENCES:
            if ref == "go-to-landmark" and scenario != "cn":
                continue  # hand-written for simple_spread's observation layout only
            reference_job(scenario, ref, seed)

    def attackers_of(scenario: str, seed: int) -> dict[str, Job] | None:
        wanted = {CONDITIONS[c].attacker for c in conds if CONDITIONS[c].uses_attacker}
        # An attacking run is trained even if ``algos`` leaves it out (an attacker, not a method, then).
        return {v: train_job(scenario, v, seed) for v in sorted(wanted)} if wanted else None

    def core_cell(scenario: str, seed: int, variants: Iterable[str]) -> None:
        attackers = attackers_of(scenario, seed)
        runs = [train_job(scenario, v, seed) for v in variants]
        for run in runs:
            for c in conds:
                eval_job(run, c, attackers)

    def history_cell(scenario: str, seed: int) -> None:
        hist = train_job(scenario, f"{ATTACKER_VARIANT}@h{h}", seed, {"history": h})
        base = train_job(scenario, ATTACKER_VARIANT, seed)
        if profile.references:
            # The learning check of an h-step policy: the untrained networks of that input size.
            reference_job(scenario, "untrained", seed, history=h)
        for c in profile.history_conditions:
            if CONDITIONS[c].attack in ("critic", "mad"):
                continue  # the PGD attacks support Markov policies only
            # Each run of the ablation under its OWN trained state adversaries (h = 4 and h = 1 alike).
            own = {ATTACKER_VARIANT: base}
            eval_job(base, c, own)
            eval_job(hist, c, {ATTACKER_VARIANT: hist})

    blocks = profile.seed_blocks or (tuple(range(seeds)),)
    blocks = tuple(tuple(x for x in b if x < seeds) for b in blocks)
    hist_seeds = seeds if profile.history_seeds is None else min(seeds, profile.history_seeds)
    for k, block in enumerate(blocks):
        for seed in block:
            for scenario in scenarios:
                if profile.references:
                    reference_jobs(scenario, seed)
                core_cell(scenario, seed, algos)
        if k == 0 or profile.seed_blocks is None:
            abl = profile.ablations if ablations is None else ablations
            if named_algos and ablations is None:
                # An algos list says which methods to run: a profile ablation it does not name is left out.
                abl = {v: x for v, x in abl.items() if v in algos}
            for variant, (abl_scenarios, abl_seeds) in abl.items():
                for seed in range(min(seeds, abl_seeds)):
                    for scenario in (s for s in abl_scenarios if s in scenarios):
                        core_cell(scenario, seed, [variant])
            if h:
                for seed in range(hist_seeds):
                    for scenario in scenarios:
                        history_cell(scenario, seed)
    return list(jobs.values())
