"""docs/tutorial.md's loop runs as written, at toy size."""

import math
import re
from pathlib import Path

import torch

DOC = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"


def test_tutorial_loop_runs_and_updates_every_part():
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 1
    code = blocks[0].replace("TOTAL_FRAMES = 20_000", "TOTAL_FRAMES = 1_500")
    assert code != blocks[0], "the toy-size substitution no longer matches the tutorial"
    ns: dict = {}
    exec(compile(code, str(DOC), "exec"), ns)
    assert math.isfinite(ns["episode_reward"])
    rollout = ns["rollout"]
    # the trained state adversaries perturb, within ε = 0.5 (L∞)
    diff = (rollout["agent", "observation"] - rollout["agent", "true_observation"]).abs()
    assert diff.max() <= 0.5 + 1e-6 and diff.max() > 0
    loss = ns["loss"]
    for name in ("actor_network", "value_network", "adversary_network"):
        online = getattr(loss, f"{name}_params").flatten_keys()
        target = getattr(loss, f"target_{name}_params").flatten_keys()
        assert any(not torch.equal(online[k], target[k]) for k in online.keys()), name
