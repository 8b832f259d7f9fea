"""Old code (500204a) with its _affine_reach cache disabled (fused Adam does not bump _version, so
the cache kept the first weights' norms): W2 round costs. usage: PYTHONPATH=/work/old19 rc_oldfixed.py <out>"""
import runpy, sys
from torchrl_mgspa.modules import actors
A = actors.FusedMultiAgentMLP
orig = A._affine_reach
def fresh(self, start, stop):
    self.__dict__.pop("_affine_reach_cache", None)
    return orig(self, start, stop)
A._affine_reach = fresh
out = sys.argv[1]
sys.argv = ["throughput.py", "--workload", "W2", "--round-costs", "--blocks", "10", "--rounds-per-block", "5", "--out", out]
runpy.run_path("/work/old19/benchmarks/throughput.py", run_name="__main__")
