"""How saturated are the trained actors? Fraction of action entries within 0.01 of the box bounds.

    python tools/diagnostics/action_saturation.py RUN_DIR [RUN_DIR ...]

Feeds 256 standard-normal observations (the same for every run, seed 0) to each group's actor and
prints, per run and group: the mean over entries of the action's std across observations (0 means
the policy ignores what it sees, so no state perturbation can change its behaviour), the fraction
of saturated entries, and the mean |pre-tanh output|.
"""

from __future__ import annotations

import json
import sys


def main(paths: list[str]) -> None:
    import torch
    from tensordict import TensorDict

    from torchrl_mgspa.evaluation import load_run

    for path in paths:
        run = load_run(path)
        out = {"run": path, "algo": run.config.algo, "episodes": run.episodes_trained}
        for g, actor in run.parts.actors.items():
            key = actor.in_keys[0]
            spec = run.parts.env.observation_spec[key]
            gen = torch.Generator().manual_seed(0)
            x = torch.randn((256, *spec.shape), generator=gen)
            with torch.no_grad():
                td = actor(TensorDict({key: x}, [256]))
            a, p = td[g, "action"], td[g, "action_param"]
            low = run.parts.specs[g].action_spec.space.low
            high = run.parts.specs[g].action_spec.space.high
            sat = ((a - low).abs() < 0.01 * (high - low)) | ((high - a).abs() < 0.01 * (high - low))
            out[g] = {"action_std_over_obs": round(float(a.std(0).mean()), 5),
                      "saturated_fraction": round(float(sat.float().mean()), 3),
                      "mean_abs_pre_tanh": round(float(p.abs().mean()), 2)}
        print(json.dumps(out))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
