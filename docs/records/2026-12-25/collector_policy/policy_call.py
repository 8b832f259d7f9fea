"""Per-call cost of the direct collector policy against the TensorDictSequential of the same modules, on one mpe2 env (the core grid's layout), cn and pp, under exploration."""
import time, torch
torch.set_num_threads(1)
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_mgspa.training.config import TrainConfig
from torchrl_mgspa.training.build import build_components
for scen in ("cn", "pp"):
    parts = build_components(TrainConfig(algo="maddpg", scenario=scen))
    env = parts.env
    td = env.reset()
    direct = parts.policy
    seq = TensorDictSequential(*[m for g in parts.actors for m in (parts.actors[g], parts.exploration[g])])
    print(scen, type(direct).__name__, td.batch_size)
    with set_exploration_type(ExplorationType.RANDOM):
        for name, pol in (("direct", direct), ("sequential", seq)) * 2:
            for _ in range(200): pol(td.clone())
            t = time.perf_counter()
            for _ in range(3000): pol(td.clone())
            print(scen, name, f"{(time.perf_counter()-t)/3000*1e6:.0f} us/call (incl. a td.clone)")
