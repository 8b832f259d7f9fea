import sys, runpy, time, json, collections
wt = sys.argv[1]; out = sys.argv[2]
sys.path.insert(0, wt + "/benchmarks")
from torchrl_mgspa.training import trainer as trmod
T = collections.defaultdict(float); N = collections.defaultdict(int)
def wrap(obj, name, label=None):
    f = getattr(obj, name); label = label or name
    def g(*a, **k):
        t0 = time.perf_counter(); r = f(*a, **k); T[label] += time.perf_counter() - t0; N[label] += 1; return r
    setattr(obj, name, g)
orig = trmod.Trainer._gradient_round
done = [False]
def gr(self, batch):
    if not done[0]:
        done[0] = True
        L = self.parts.loss
        for n in ("loss_value", "loss_actor"):
            wrap(L, n)
        wrap(self.parts.updater, "step", "soft_update")
        wrap(self.buffer, "sample", "sample")
        for k, o in self.parts.optimizers.items():
            wrap(o, "step", "adam_" + k)
            wrap(o, "zero_grad", "zero_" + k)
        import torch
        f = torch.Tensor.backward
        def bw(t, *a, **k):
            t0 = time.perf_counter(); r = f(t, *a, **k); T["backward"] += time.perf_counter() - t0; N["backward"] += 1; return r
        torch.Tensor.backward = bw
        cg = torch.nn.utils.clip_grad_norm_
        def cgn(*a, **k):
            t0 = time.perf_counter(); r = cg(*a, **k); T["clip"] += time.perf_counter() - t0; return r
        torch.nn.utils.clip_grad_norm_ = cgn
    t0 = time.perf_counter(); r = orig(self, batch); T["round"] += time.perf_counter() - t0; N["round"] += 1
    return r
trmod.Trainer._gradient_round = gr
sys.argv = [wt + "/benchmarks/throughput.py", "--workload", "W1", "--algo", "maddpg", "--share-params", "--other-actions", "policy",
            "--alone-fraction", "0", "--threads", "1", "--seed", "0", "--out", out]
import gc
GC = collections.defaultdict(float); GCN = collections.defaultdict(int); _st = {}
def cb(phase, info):
    if phase == "start": _st["t"] = time.perf_counter()
    else: GC[info["generation"]] += time.perf_counter() - _st["t"]; GCN[info["generation"]] += 1
gc.callbacks.append(cb)
t0 = time.perf_counter()
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit:
    pass
tot = time.perf_counter() - t0
print(wt.split('/')[-1], "total %.2f" % tot, {k: "%.3f" % v for k, v in sorted(T.items())}, dict(N)); print('   gc s', {k: round(v, 3) for k, v in GC.items()}, dict(GCN), 'objects', len(gc.get_objects())); import resource; ru = resource.getrusage(resource.RUSAGE_SELF); print('   maxrss MB', ru.ru_maxrss // 1024, 'minflt', ru.ru_minflt, 'majflt', ru.ru_majflt, 'nvcsw', ru.ru_nvcsw, 'nivcsw', ru.ru_nivcsw, 'utime', round(ru.ru_utime, 2), 'stime', round(ru.ru_stime, 2))
