"""The README's example runs as written (so it cannot rot)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs_and_trains_all_three_parts():
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) == 1
    code = blocks[0].replace("total_frames=5_000", "total_frames=600")
    ns: dict = {}
    exec(compile(code, str(README), "exec"), ns)
    loss = ns["loss"]
    # every parameter group moved away from its target copy: all three optimisers stepped
    import torch

    for name in ("actor_network", "value_network", "adversary_network"):
        online = getattr(loss, f"{name}_params").flatten_keys()
        target = getattr(loss, f"target_{name}_params").flatten_keys()
        assert any(not torch.equal(online[k], target[k]) for k in online.keys()), name
