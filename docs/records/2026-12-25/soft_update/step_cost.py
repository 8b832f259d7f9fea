"""Per-step cost of FlatSoftUpdate and torchrl's SoftUpdate on the cn losses (MADDPG, RMAAC), and whether five steps of each give bitwise equal targets."""
import time, torch, copy
torch.set_num_threads(1)
from torchrl.objectives import SoftUpdate
from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.build import build_components
from torchrl_mgspa.objectives import FlatSoftUpdate
for algo in ("maddpg", "rmaac"):
    cfg = TrainConfig(algo=algo, scenario="cn")
    parts = build_components(cfg)
    loss = parts.loss
    # equality: perturb sources, step both from a copy of the same state
    with torch.no_grad():
        for p in loss.parameters(): p.add_(torch.randn_like(p) * 0.1)
    sd0 = copy.deepcopy(loss.state_dict())
    flat = FlatSoftUpdate(loss, tau=0.01)
    for _ in range(5): flat.step()
    sd_flat = copy.deepcopy(loss.state_dict())
    loss.load_state_dict(sd0)
    plain = SoftUpdate(loss, tau=0.01)
    for _ in range(5): plain.step()
    sd_plain = loss.state_dict()
    same = all(torch.equal(sd_flat[k], sd_plain[k]) for k in sd_flat)
    n = sum(1 for k in sd_flat)
    for name, up in (("flat", flat), ("plain", plain), ("flat", flat), ("plain", plain)):
        t = time.perf_counter()
        for _ in range(2000): up.step()
        dt = (time.perf_counter() - t) / 2000
        print(algo, name, f"{dt*1e3:.3f} ms/step", "bitwise equal after 5 steps:", same, n, "entries")
