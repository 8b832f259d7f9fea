"""Hand-derived input gradients of a :class:`~torchrl_mgspa.modules.actors.FusedMultiAgentMLP`.

Used only by M3DDPG's closed-form attack and RMAAC's hand-written regulariser correction; every
other gradient in the package comes from autograd. Everything is AGENT-MAJOR, the layout of the
network's batched matmuls: ``(n_agents, B, features)`` (:meth:`FusedMultiAgentMLP.first_layer`).

The maths. Write the network as ``z_1 = W_1 x + c_1``, ``h_l = σ(z_l)``, ``z_{l+1} = W_{l+1} h_l +
c_{l+1}``, output ``y = z_L``. For a cotangent ``v`` at the output, the chain rule gives

    δ_L = v,   δ_l = σ'(z_l) ⊙ (W_{l+1}ᵀ δ_{l+1}),   vᵀ ∂y/∂x = W_1ᵀ δ_1,

with ``σ'(z) = 1[z > 0]`` for ReLU (0 at 0, as autograd's) and ``1 − tanh(z)²`` for tanh, both
read from the activation's output ``h`` (:func:`_hidden_backward`). :func:`input_vjp` is this
product without a graph; :func:`relu_pass` the same for a one-output ReLU network, started from the
first layer's pre-activation ``z_1`` (so that a caller can assemble ``z_1`` from column blocks).

Affine certificate (:func:`certify_affine`). A ReLU network is affine wherever no hidden unit
changes sign. Move the input by ``Δ`` in columns ``start:stop`` with ``‖Δ‖₂ ≤ r``. Unit k of the
first hidden layer moves by at most ``‖W_1[k, start:stop]‖₂ · r`` (Cauchy–Schwarz), and a layer's
change is bounded by the previous one's through ``‖Δh_l‖₂ ≤ ‖W_l‖_F ‖Δh_{l-1}‖₂`` (ReLU only shrinks
it). If every hidden layer's ``min_k |z_{l,k}|`` exceeds its bound, no unit changes sign on the
whole segment, so ``y(x + Δ) = y(x) + ∇y · Δ`` and ``∇y(x + Δ) = ∇y(x)`` exactly. The certificate
is conservative: False never claims an affine segment that is not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from torchrl_mgspa.modules.actors import FusedMultiAgentMLP, affine

__all__ = ["ReluPass", "certify_affine", "input_gradient", "input_vjp", "is_piecewise_linear", "relu_pass"]


@dataclass(frozen=True)
class ReluPass:
    """What :func:`relu_pass` returns, agent-major.

    Attributes:
        value: the output ``(n, B, 1)``.
        grad_pre: ``∂value/∂pre`` ``(n, B, H)`` (None from ``relu_pass(..., with_grad=False)``).
        activations: the hidden layers' ReLU outputs, ``(n, B, H_l)`` each.
        pre_activations: the hidden layers' ReLU inputs z, ``(n, B, H_l)`` each (the first is the
            caller's ``pre``), from which :func:`certify_affine` reads ``min_k |z_k|``.
    """

    value: torch.Tensor
    grad_pre: torch.Tensor | None
    activations: list[torch.Tensor]
    pre_activations: list[torch.Tensor]


def _linear_names(net: FusedMultiAgentMLP) -> list[str] | None:
    """Names of the Linear layers if ``net`` is a fused ``Linear (ReLU Linear)*`` stack with one output."""
    plan = net.layer_plan
    if not plan or len(plan) % 2 == 0:
        return None
    for idx, (kind, item) in enumerate(plan):
        if (kind != "linear") if idx % 2 == 0 else (kind != "act" or type(item) is not nn.ReLU):
            return None
    names = [item for kind, item in plan if kind == "linear"]
    return names if net.params.get((names[-1], "weight")).shape[-2] == 1 else None


def is_piecewise_linear(net: nn.Module) -> bool:
    """Whether :func:`relu_pass` applies: a fused ``Linear (ReLU Linear)*`` stack with one output."""
    return isinstance(net, FusedMultiAgentMLP) and _linear_names(net) is not None


def _hidden_backward(g: torch.Tensor, weights: list[torch.Tensor], acts: list[type],
                     outs: list[torch.Tensor]) -> torch.Tensor:
    """The cotangent ``g`` at the LAST activation's output carried back to ``δ_1`` at the first
    layer's pre-activation (the module docstring's recursion): through that activation,
    ``weights[-2]``, ..., ``weights[1]``, the first activation. ``weights`` are all the Linear
    weights in order, ``acts[l]`` the l-th activation's class (ReLU or Tanh), ``outs[l]`` its output."""
    for idx in range(len(outs) - 1, -1, -1):
        out = outs[idx]
        g = torch.ops.aten.threshold_backward(g, out, 0) if acts[idx] is nn.ReLU else torch.ops.aten.tanh_backward(g, out)
        if idx:
            g = torch.matmul(g, weights[idx])
    return g


def relu_pass(net: FusedMultiAgentMLP, pre: torch.Tensor, *, with_grad: bool = True) -> ReluPass:
    """Output and ``∂output/∂pre`` of a one-output ReLU network from its first layer's pre-activation.

    ``pre`` is ``(n, B, H)`` (:meth:`FusedMultiAgentMLP.first_layer`, possibly summed over column
    blocks). No graph is built: M3DDPG needs this gradient at every actor step, and evaluates the
    attacked point from it in closed form. ``with_grad=False`` leaves ``grad_pre`` None.
    """
    names = _linear_names(net)
    if names is None:
        raise ValueError("relu_pass needs a fused Linear/ReLU stack with one output (see is_piecewise_linear)")
    # Each parameter is read once per call: a TensorDictParams lookup costs about as much as one of
    # these small kernels, and M3DDPG calls this several times per update round.
    layers = [(net.params.get((name, "weight")), net.params.get((name, "bias"))) for name in names]
    with torch.no_grad():
        z, activations, pre_activations = pre, [], []
        for w, b in layers[1:]:
            pre_activations.append(z)
            h = torch.relu(z)
            activations.append(h)
            z = affine(h, w, b)
        if not with_grad:
            return ReluPass(value=z, grad_pre=None, activations=activations, pre_activations=pre_activations)
        # δ_L = 1 (one output), so δ_L times the last weight is that weight in every row
        last = layers[-1][0]  # (n, 1, H) or (1, H)
        top = last.expand(z.shape[0], z.shape[1], last.shape[-1])
        grad_pre = _hidden_backward(top, [w for w, _ in layers], [nn.ReLU] * len(activations), activations)
    return ReluPass(value=z, grad_pre=grad_pre, activations=activations, pre_activations=pre_activations)


def input_gradient(net: FusedMultiAgentMLP, grad_pre: torch.Tensor, start: int, stop: int) -> torch.Tensor:
    """``∂output/∂x[..., start:stop]``, agent-major ``(n, B, stop - start)``, from :func:`relu_pass`'s ``grad_pre``."""
    w = net.params.get((net.layer_plan[0][1], "weight"))[..., start:stop]  # (n, H, k) or (H, k)
    with torch.no_grad():
        # The product (wᵀ grad_preᵀ)ᵀ, the same sums as grad_pre @ w: MKL's batched GEMM is several
        # times slower when its output is only k (a few action columns) wide than when it is k high
        # (docs/performance.md).
        return torch.matmul(w.transpose(-1, -2), grad_pre.transpose(-1, -2)).transpose(-1, -2)


def certify_affine(net: FusedMultiAgentMLP, relu: ReluPass, step_norm: torch.Tensor | float, start: int, stop: int) -> torch.Tensor:
    """Whether ``net`` is affine on the whole segment from the input of ``relu`` to that input plus any
    change of Euclidean norm ≤ ``step_norm`` in columns ``start:stop``, per agent and sample (the
    bound of the module docstring). ``step_norm`` broadcasts to ``(n, B)``; returns a bool ``(n, B)``."""
    weights = [net.params.get((name, "weight")) for name in _linear_names(net)[:-1]]
    ok, scale = None, None
    with torch.no_grad():
        for idx, (w, z) in enumerate(zip(weights, relu.pre_activations)):
            w = w[..., start:stop] if idx == 0 else w
            row_max = w.norm(dim=-1).amax(-1)  # (n,) or ()
            if w.ndim == 3:
                row_max = row_max.unsqueeze(-1)
            reach = row_max if scale is None else scale * row_max
            good = z.abs().amin(-1) > step_norm * reach
            ok = good if ok is None else ok & good
            if idx + 1 < len(weights):  # (the last hidden layer's gain would bound nothing)
                # ‖Δh_l‖ ≤ ‖W_l‖_F ‖Δh_{l-1}‖. The spectral norm would be tighter but costs an SVD; a
                # looser bound only sends a few more samples through the caller's exact re-evaluation.
                gain = w.flatten(1).norm(dim=-1).unsqueeze(-1) if w.ndim == 3 else w.norm()
                scale = gain if scale is None else scale * gain
    return ok


def input_vjp(net: FusedMultiAgentMLP, x: torch.Tensor, v: torch.Tensor, *,
              activations: list[torch.Tensor] | None = None) -> torch.Tensor | None:
    """``vᵀ ∂out/∂x`` for the input ``x`` ``(*B, n, in)`` and a cotangent ``v`` ``(*B, n, out)``, by
    hand and without a graph; None unless ``net`` is a fused Linear stack with ReLU/Tanh activations.

    RMAAC's joint step needs this for its actor regulariser's share of the input gradient only;
    ``torch.autograd.grad`` through the actor graph costs several times these few matmuls.
    ``activations``: the hidden activations of the forward on ``x``
    (:meth:`FusedMultiAgentMLP.forward_with_activations`), used instead of running it again; the
    forward is recomputed when they are not given or do not fit.
    """
    plan = net.layer_plan
    if not plan or plan[-1][0] != "linear":
        return None
    acts = [item for kind, item in plan if kind == "act"]
    if any(type(act) not in (nn.ReLU, nn.Tanh) for act in acts):
        return None
    weights = [net.params.get((item, "weight")) for kind, item in plan if kind == "linear"]
    batch, n = x.shape[:-2], net.n_agents
    rows = math.prod(batch)
    with torch.no_grad():
        outs = activations
        if outs is None or len(outs) != len(acts) or any(tuple(h.shape[:2]) != (n, rows) for h in outs):
            # (contiguous: every agent's row, also where identical rows share memory)
            _, outs = net.forward_with_activations(x.contiguous())
            if outs is None:
                return None
        g = torch.matmul(v.reshape(-1, n, v.shape[-1]).transpose(0, 1), weights[-1])
        g = torch.matmul(_hidden_backward(g, weights, [type(a) for a in acts], outs), weights[0])
    return g.transpose(0, 1).reshape(*batch, n, g.shape[-1])
