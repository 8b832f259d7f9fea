"""throughput.py on the OLD code (500204a) with its stale certification cache switched off.

OLD kept M3DDPG's certification norms (``FusedMultiAgentMLP._affine_reach``) keyed on the weights'
``_version``, which fused Adam never bumps; here every call recomputes them, as the renovated code
does. usage: PYTHONPATH=<OLD worktree> python oldfixed_run.py <OLD worktree> <throughput.py args...>
"""
import runpy
import sys

from torchrl_mgspa.modules import actors

_reach = actors.FusedMultiAgentMLP._affine_reach


def _fresh_reach(self, start, stop):
    self.__dict__.pop("_affine_reach_cache", None)
    return _reach(self, start, stop)


actors.FusedMultiAgentMLP._affine_reach = _fresh_reach
worktree = sys.argv[1]
sys.argv = ["throughput.py"] + sys.argv[2:]
runpy.run_path(f"{worktree}/benchmarks/throughput.py", run_name="__main__")
