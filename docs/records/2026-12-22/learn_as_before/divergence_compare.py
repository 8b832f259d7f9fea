"""Relative distance between the online networks of two divergence_run.py outputs:
‖θ_a − θ_b‖ / ‖θ_b‖ over every floating-point entry of the loss's state dict but the targets.

    python divergence_compare.py A.pt B.pt
"""
import sys

import torch

a, b = (torch.load(p, weights_only=True) for p in sys.argv[1:3])
keys = [k for k in a if k in b and "target" not in k and a[k].is_floating_point()]
num = sum(((a[k].double() - b[k].double()) ** 2).sum() for k in keys)
den = sum((b[k].double() ** 2).sum() for k in keys)
print(f"{(num / den).sqrt().item():.2e}")
