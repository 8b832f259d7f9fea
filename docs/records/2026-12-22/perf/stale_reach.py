"""Old code (500204a): how stale is FusedMultiAgentMLP._affine_reach's cache under fused Adam?"""
import runpy, sys, torch
from torchrl_mgspa.modules import actors
A = actors.FusedMultiAgentMLP
orig = A._affine_reach
stats = {"calls": 0, "hits": 0, "max_rel": 0.0}
def patched(self, start, stop):
    before = self.__dict__.get("_affine_reach_cache")
    out = orig(self, start, stop)
    stats["calls"] += 1
    if before is not None and self.__dict__["_affine_reach_cache"] is before:
        stats["hits"] += 1
        self.__dict__.pop("_affine_reach_cache")
        fresh = orig(self, start, stop)
        self.__dict__["_affine_reach_cache"] = before
        rel = max(float(((a - b).abs() / b.abs()).max()) for a, b in zip(out, fresh))
        stats["max_rel"] = max(stats["max_rel"], rel)
    return out
A._affine_reach = patched
sys.argv = ["throughput.py"] + sys.argv[1:]
try:
    runpy.run_path("/work/old19/benchmarks/throughput.py", run_name="__main__")
finally:
    print("STALE", stats, flush=True)
