"""Deterministic agent actors π^i(s̃^i), one tensordict module per group, and the collector policy.

Each group's actor is a torchrl :class:`~torchrl.modules.MultiAgentMLP` (decentralised: agent i reads
only its own ``(group, "observation")``, which is the PERTURBED s̃ when a ``StatePerturbation``
transform is appended) followed by torchrl's :class:`~torchrl.modules.TanhModule`, which maps the
network output into the action spec's box (mpe2: [0, 1]^5, VMAS: [-1, 1]^d).

Exploration is separate (torchrl's :class:`~torchrl.modules.AdditiveGaussianModule`, active only in
``ExplorationType.RANDOM``): the loss modules use the bare actors, the collector uses
:func:`make_collector_policy`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, TanhModule

__all__ = [
    "FusedMultiAgentMLP",
    "GroupSpec",
    "group_specs",
    "make_actors",
    "make_collector_policy",
    "make_exploration",
]


def _activate(act: nn.Module, h: torch.Tensor, owned: bool) -> torch.Tensor:
    """``act(h)``, in place where that is safe: ``h`` is the layer's own fresh output (``owned``:
    not the caller's input, read by nothing else, and not a view, whose in-place update autograd
    would have to copy back into its base) and ``act`` is a ReLU or a Tanh.

    Why: at a gradient step's sizes ((3, 1024, 64) floats, larger than the core's L2 cache) an
    out-of-place activation writes a second tensor that must first be fetched, in place it rewrites
    one that is still in the cache (docs/performance.md has the measured gain). ReLU's and
    Tanh's backward read their output, which autograd keeps for relu_/tanh_ as for relu/tanh: the
    same numbers either way.
    """
    if owned and h._base is None:
        if type(act) is nn.ReLU:
            return torch.relu_(h)
        if type(act) is nn.Tanh:
            return torch.tanh_(h)
    return act(h)


class FusedMultiAgentMLP(MultiAgentMLP):
    """A :class:`~torchrl.modules.MultiAgentMLP` whose per-agent (unshared, decentralised) forward is
    one batched matmul per layer instead of ``torch.vmap`` over a functional call.

    Same parameters, same layout (``params`` stacked ``(n_agents, out, in)``), same state dict and
    same maths as its parent, so checkpoints and functional parameter swaps (``to_module``) work
    unchanged. vmap re-enters the functional machinery for every call, which on a 2×64 network
    costs more than the arithmetic; ``baddbmm`` over the agent dimension does the same products
    in one kernel per layer. An input that is the SAME for
    every agent (an ``expand`` along the agent dimension, stride 0 — a centralised critic's joint
    vector) runs the first layer as a single ``(B, D) @ (D, n·out)`` matmul.

    With shared parameters, an input whose rows are identical (stride 0) is evaluated once and the
    output expanded to every agent. Anything else (other shared-parameter inputs, centralised input,
    several inputs) falls back to the parent.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        plan: list[tuple[str, Any]] = []
        for name, child in self._empty_net.named_children():
            if isinstance(child, nn.Linear):
                plan.append(("linear", name))
            elif isinstance(child, (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.Sigmoid, nn.GELU, nn.SiLU)):
                plan.append(("act", child))  # stateless, elementwise: any layout will do
            else:
                plan = []
                break
        # Only the plain Linear/activation stack of torchrl's MLP is fused.
        fusable = bool(plan) and not self.centralized and self.agent_dim == -2
        self._plan = plan if fusable and not self.share_params else None
        self._shared_plan = plan if fusable and self.share_params else None

    def _shared_layers(self, h: torch.Tensor, plan, *, owned: bool = False) -> torch.Tensor:
        # The parent runs the shared net under ``params.to_module(...)`` on every call; its
        # tensordict bookkeeping costs about as much as a 2x64 layer, so read the (possibly
        # swapped-in target) parameters directly. ``owned``: the caller hands over ``h`` (see _activate).
        params = self.params
        for kind, item in plan:
            if kind == "act":
                h = _activate(item, h, owned)
                self._record(h, "batch_major")
            else:
                h = torch.nn.functional.linear(h, params.get((item, "weight")), params.get((item, "bias")))
                owned = True
        return h

    def _record(self, h: torch.Tensor, layout: str) -> None:
        recorded = self.__dict__.get("_recorded")
        if recorded is not None:
            recorded.append((layout, h.detach()))

    @contextlib.contextmanager
    def recording(self) -> Iterator[list]:
        """Within it, :meth:`forward` keeps every activation's output (detached) in the yielded list,
        for :meth:`input_vjp` to reuse instead of recomputing the forward."""
        recorded: list = []
        self.__dict__["_recorded"] = recorded
        try:
            yield recorded
        finally:
            self.__dict__.pop("_recorded", None)

    def _shared_forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._shared_layers(x, self._shared_plan)

    def forward_shared_row(self, row: torch.Tensor) -> torch.Tensor:
        """The shared network on ONE ``(*B, in)`` input that every agent reads, ``(*B, out)``: what
        :meth:`forward` computes for each agent of an input whose rows are that input."""
        if self._shared_plan is None:
            raise ValueError("forward_shared_row needs a fused network with shared parameters")
        return self._shared_forward(row)

    # ------------------------------------------------------------ first layer in column blocks
    @property
    def supports_split(self) -> bool:
        """Whether :meth:`first_layer_block` / :meth:`forward_from_first_layer` are available (the
        fused plain Linear/activation stacks)."""
        plan = self._plan if self._plan is not None else self._shared_plan
        return plan is not None and plan[0][0] == "linear"

    def first_layer_block(self, x: torch.Tensor, start: int, stop: int, *, bias: bool,
                          agent_major: bool = False) -> torch.Tensor:
        """The first layer's product with input columns ``start:stop`` only: ``x @ W[:, start:stop]ᵀ``
        (``+ b`` if ``bias``), shape ``(*B, n_agents, hidden)``.

        The first layer is linear, so the pre-activation of a joint vector ``[x_A, x_B]`` is the sum
        of its column blocks' products; a block that stays fixed over many calls (a centralised
        critic's state part during the actor steps) is multiplied once. ``x`` is ``(*B, n, stop -
        start)``; identical rows (stride 0) are multiplied once. ``agent_major=True`` returns the
        product as ``(n, prod(B), hidden)`` (the layout of :meth:`relu_pass`).
        """
        plan = self._plan if self._plan is not None else self._shared_plan
        name = plan[0][1]
        weight = self.params.get((name, "weight"))[..., start:stop]  # (n, H, k) or (H, k)
        b = self.params.get((name, "bias")) if bias else None
        n = self.n_agents
        batch = x.shape[:-2]
        if agent_major and self._shared_plan is None and x.stride(-2) == 0:
            # one input for every agent: (B, k) against each agent's weight, straight into (n, B, H)
            flat = x.reshape(-1, *x.shape[-2:]).select(-2, 0)
            if b is None:
                return torch.matmul(flat, weight.transpose(-1, -2))
            # the bias in the product (one (n, B, H) temporary fewer than matmul + add)
            return torch.baddbmm(b.unsqueeze(-2), flat.expand(weight.shape[0], *flat.shape), weight.transpose(-1, -2))
        if agent_major and self._shared_plan is not None:
            flat = x.reshape(-1, *x.shape[-2:])
            return self.first_layer_block(flat, start, stop, bias=bias).transpose(0, 1).contiguous()
        if self._shared_plan is not None:
            if x.stride(-2) == 0:
                out = torch.nn.functional.linear(x.select(-2, 0), weight, b)
                return out.unsqueeze(-2).expand(*batch, n, out.shape[-1])
            return torch.nn.functional.linear(x, weight, b)
        if x.stride(-2) == 0:
            flat = x.select(-2, 0).reshape(-1, x.shape[-1])
            out = torch.nn.functional.linear(flat, weight.reshape(-1, weight.shape[-1]),
                                             None if b is None else b.reshape(-1))
            return out.view(*batch, n, weight.shape[-2])
        rows = x.reshape(-1, n, x.shape[-1]).transpose(0, 1)  # (n, B, k)
        h = torch.bmm(rows, weight.transpose(-1, -2)) if b is None else torch.baddbmm(b.unsqueeze(-2), rows, weight.transpose(-1, -2))
        return h if agent_major else h.transpose(0, 1).reshape(*batch, n, h.shape[-1])

    def first_layer_own_slots(self, x: torch.Tensor, start: int, *, agent_major: bool = False,
                              add_to: torch.Tensor | None = None, inplace: bool = False) -> torch.Tensor:
        """Row i times the first-layer columns of ITS OWN slot of a per-agent block: the block starts
        at input column ``start`` and holds ``n_agents`` slots of ``d = x.shape[-1]`` columns; row i
        (agent i) is multiplied by slot i's columns only (no bias). ``x``: ``(*B, n, d)``, result
        ``(*B, n, hidden)``: the part of the pre-activation that agent i's own entry contributes
        (``agent_major=True``: ``(n, prod(B), hidden)``). ``add_to`` (agent-major only): a tensor
        of the result's shape that the product is added to, in the same kernel (``baddbmm``: no
        temporary for the product); ``inplace=True``: ``add_to`` is a temporary of the caller's that
        the product is added INTO (``baddbmm_``: no copy of it either).
        """
        if add_to is not None and not agent_major:
            raise ValueError("first_layer_own_slots(add_to=...) needs agent_major=True")
        if inplace and add_to is None:
            raise ValueError("first_layer_own_slots(inplace=True) needs add_to")
        plan = self._plan if self._plan is not None else self._shared_plan
        weight = self.params.get((plan[0][1], "weight"))
        n, d = self.n_agents, x.shape[-1]
        block = weight[..., start:start + n * d].unflatten(-1, (n, d))
        if self._shared_plan is not None:
            per_row = block.permute(1, 0, 2)  # (n, H, d): the same weight, slot i for row i
        else:
            per_row = torch.diagonal(block, dim1=0, dim2=2).permute(2, 0, 1)  # (n, H, d): W_i's slot i
        batch = x.shape[:-2]
        rows = x.reshape(-1, n, d).transpose(0, 1)  # (n, B, d)
        if add_to is not None:
            if inplace:
                return add_to.baddbmm_(rows, per_row.transpose(-1, -2))
            return torch.baddbmm(add_to, rows, per_row.transpose(-1, -2))
        h = torch.bmm(rows, per_row.transpose(-1, -2))
        return h if agent_major else h.transpose(0, 1).reshape(*batch, n, h.shape[-1])

    def forward_from_first_layer(self, pre: torch.Tensor, *, agent_major: bool = False,
                                 consume: bool = False) -> torch.Tensor:
        """The rest of the network from the first layer's pre-activation ``pre`` ``(*B, n, hidden)``
        (the sum of :meth:`first_layer_block` over all column blocks, one of them with the bias).
        ``agent_major=True`` (per-agent parameters only): ``pre`` is ``(n, prod(B), hidden)`` and
        the result ``(prod(B), n, out)``. ``consume=True``: ``pre`` is a temporary the caller
        never reads again, so the first activation may overwrite it (one tensor fewer written)."""
        n = self.n_agents
        if agent_major:
            if self._plan is None:
                raise ValueError("forward_from_first_layer(agent_major=True) needs per-agent parameters")
            return self._agent_major_layers(pre, owned=consume).transpose(0, 1)
        batch = pre.shape[:-2]
        if self._shared_plan is not None:
            if pre.stride(-2) == 0:  # identical rows: run one
                h = self._shared_layers(pre.select(-2, 0), self._shared_plan[1:])
                return h.unsqueeze(-2).expand(*batch, n, h.shape[-1])
            return self._shared_layers(pre, self._shared_plan[1:], owned=consume)
        h = self._agent_major_layers(pre.reshape(-1, n, pre.shape[-1]).transpose(0, 1))  # (n, B, H) in
        return h.transpose(0, 1).reshape(*batch, n, h.shape[-1])

    def _agent_major_layers(self, h: torch.Tensor, *, owned: bool = False) -> torch.Tensor:
        """The per-agent layers after the first one, on ``(n, B, hidden)`` (``owned``: see _activate)."""
        params = self.params
        for kind, item in self._plan[1:]:
            if kind == "act":
                h = _activate(item, h, owned)
                self._record(h, "agent_major")
            else:
                w, b = params.get((item, "weight")), params.get((item, "bias"))
                h = torch.baddbmm(b.unsqueeze(-2), h, w.transpose(-1, -2))
                owned = True
        return h

    # ------------------------------------------------------------ piecewise-linear pass, no autograd
    def _relu_linears(self) -> list[str] | None:
        """Names of the Linear layers if the net is ``Linear (ReLU Linear)*`` with one output, else None.

        Read from the layer plan and the output layer's shape, both fixed at construction, so it is
        worked out once (M3DDPG's closed form asks for it about ten times per update round)."""
        cached = self.__dict__.get("_relu_linears_cache", False)
        if cached is not False:
            return cached
        plan = self._plan if self._plan is not None else self._shared_plan
        names = None
        if plan is not None and len(plan) % 2 == 1 and all(
                (kind == "linear") if idx % 2 == 0 else (kind == "act" and type(item) is nn.ReLU)
                for idx, (kind, item) in enumerate(plan)):
            names = [item for kind, item in plan if kind == "linear"]
            if self.params.get((names[-1], "weight")).shape[-2] != 1:
                names = None
        self.__dict__["_relu_linears_cache"] = names
        return names

    @property
    def is_piecewise_linear(self) -> bool:
        """Whether :meth:`relu_pass` applies: a fused ``Linear (ReLU Linear)*`` stack with one output."""
        return self._relu_linears() is not None

    def relu_pass(self, pre: torch.Tensor, *, with_grad: bool = True, with_min_abs: bool = True) -> ReluPass:
        """Output and input gradient of the network from its first layer's pre-activation, by hand.

        Everything here is AGENT-MAJOR: ``pre`` is ``(n_agents, B, H)`` (as
        :meth:`first_layer_block` gives with ``agent_major=True``), the output ``(n, B, 1)``,
        ``∂output/∂pre`` ``(n, B, H)``. Written out instead of ``torch.autograd.grad`` because
        M3DDPG needs this gradient at every actor step without a graph: a ReLU net is affine
        between its activation boundaries, so the loss evaluates the attacked point from it in
        closed form (:class:`~torchrl_mgspa.objectives.M3DDPGLoss`). Runs under ``no_grad``; only
        kernels that are fast on CPU here (``threshold_backward`` is ReLU's own backward; a bool
        mask or ``torch.where`` with a scalar is 5-15× slower at these sizes). ``with_grad=False``
        leaves ``grad_pre`` None (the forward only); ``with_min_abs=False`` leaves ``min_abs`` None
        (no :meth:`certify_affine` on it).

        Each hidden pre-activation's ``min_k |z_k|`` (all :meth:`certify_affine` needs of it) is
        taken the moment it is made, while it is still in the cache, and then every ReLU after the
        first overwrites its own fresh pre-activation (the first one's is the caller's ``pre``);
        the backward's masks come from the activations, positive exactly where their inputs are.
        """
        names = self._relu_linears()
        if names is None:
            raise ValueError("relu_pass needs a fused Linear/ReLU stack with one output (see is_piecewise_linear)")
        params = self.params
        with torch.no_grad():
            z, activations, min_abs, weights = pre, [], [] if with_min_abs else None, []
            for name in names[1:]:
                w, b = params.get((name, "weight")), params.get((name, "bias"))
                weights.append(w)
                if with_min_abs:
                    min_abs.append(z.abs().amin(-1))
                h = torch.relu(z) if z is pre else z.relu_()
                activations.append(h)
                z = (torch.baddbmm(b.unsqueeze(-2), h, w.transpose(-1, -2)) if w.ndim == 3
                     else torch.nn.functional.linear(h, w, b))
            value = z
            if not with_grad:
                return ReluPass(value=value, grad_pre=None, activations=activations, min_abs=min_abs)
            weights.insert(0, params.get((names[0], "weight")))
            # ReLU's derivative from the sign of its input, 0 at 0 as autograd's. The output is one
            # unit, so the cotangent 1 times the last weight is that weight in every row: an expand,
            # not a (n, B, 1) @ (n, 1, H) product (a K=1 matmul costs ~2.5x the expand's consumer).
            last = weights[-1]
            first = last.expand(*value.shape[:-1], last.shape[-1]) if last.ndim == 2 else last.expand(-1, value.shape[-2], -1)
            delta = _hidden_backward(None, weights, [nn.ReLU] * len(activations), activations, first_product=first)
        return ReluPass(value=value, grad_pre=delta, activations=activations, min_abs=min_abs)

    def input_gradient(self, grad_pre: torch.Tensor, start: int, stop: int) -> torch.Tensor:
        """``∂output/∂x[..., start:stop]``, agent-major ``(n, B, stop - start)``, from :meth:`relu_pass`'s ``grad_pre``."""
        w = self.params.get((self._relu_linears()[0], "weight"))[..., start:stop]  # (n, H, k) or (H, k)
        with torch.no_grad():
            return torch.matmul(grad_pre, w)

    def input_vjp(self, x: torch.Tensor, v: torch.Tensor, recorded: list | None = None) -> torch.Tensor | None:
        """``vᵀ ∂out/∂x`` for the input ``x`` ``(*B, n, in)`` and a cotangent ``v`` ``(*B, n, out)``, by
        hand and without a graph; None if the net is not a fused Linear/ReLU/Tanh stack.

        ``recorded``: what :meth:`recording` kept from the forward on ``x``; without it (or if it
        does not fit) the forward is recomputed. RMAAC's joint step needs this for its actor
        regulariser's share of the input gradient only; ``torch.autograd.grad`` through the actor
        graph costs several times these few matmuls here.
        """
        plan = self._plan if self._plan is not None else self._shared_plan
        if plan is None or plan[0][0] != "linear" or plan[-1][0] != "linear":
            return None
        acts = [item for kind, item in plan if kind == "act"]
        if any(type(act) not in (nn.ReLU, nn.Tanh) for act in acts):
            return None
        n, batch, params = self.n_agents, x.shape[:-2], self.params
        per_agent = self._plan is not None
        layout = "agent_major" if per_agent else "batch_major"
        rows = math.prod(batch)
        weights = [params.get((item, "weight")) for kind, item in plan if kind == "linear"]
        with torch.no_grad():
            outs = None
            if recorded is not None and len(recorded) == len(acts):
                outs = [h for tag, h in recorded]
                shape = (n, rows) if per_agent else (*batch, n)
                if any(tag != layout or tuple(h.shape[:-1]) != shape for tag, h in recorded):
                    outs = None
            if outs is None:  # recompute the activations' outputs
                h = x.reshape(-1, n, x.shape[-1]).transpose(0, 1) if per_agent else x
                outs = []
                for kind, item in plan[:-1]:  # the last layer's output is not needed, only its weight
                    if kind == "act":
                        h = item(h)
                        outs.append(h)
                    else:
                        w, b = params.get((item, "weight")), params.get((item, "bias"))
                        h = torch.baddbmm(b.unsqueeze(-2), h, w.transpose(-1, -2)) if per_agent else torch.nn.functional.linear(h, w, b)
            g = v.reshape(-1, n, v.shape[-1]).transpose(0, 1) if per_agent else v
            g = torch.matmul(_hidden_backward(g, weights, [type(a) for a in acts], outs), weights[0])
        return g.transpose(0, 1).reshape(*batch, n, g.shape[-1]) if per_agent else g

    def certify_affine(self, relu: ReluPass, step_norm: torch.Tensor, start: int, stop: int) -> torch.Tensor:
        """Whether the net is affine on the whole segment from the input of ``relu`` to that input
        plus any change of Euclidean norm ≤ ``step_norm`` in columns ``start:stop``, per agent and sample.

        True where no ReLU unit can change sign along it: a hidden unit k of layer l moves by at most
        ``‖W_l[k]‖₂ · ‖Δh_{l-1}‖₂`` (Cauchy–Schwarz, with ``‖Δh_0‖ ≤ step_norm`` and the first
        layer's columns ``start:stop``), and ``‖Δh_l‖₂ ≤ ‖W_l‖_F ‖Δh_{l-1}‖₂``; so ``min_k |z_{l,k}|``
        above that bound in every hidden layer certifies it. Then ``out(x + Δ) = out(x) + ∇out · Δ``
        and the gradient is unchanged, exactly. ``step_norm`` broadcasts to ``(n, B)`` (e.g. ``(n,
        1)``). Returns a bool ``(n, B)``; False is conservative, never wrong.
        """
        if relu.min_abs is None:
            raise ValueError("certify_affine needs a relu_pass made with with_min_abs=True")
        with torch.no_grad():
            ok = None
            for low, reach in zip(relu.min_abs, self._affine_reach(start, stop)):
                good = low > step_norm * reach  # (n, B)
                ok = good if ok is None else ok & good
        return ok

    def _affine_reach(self, start: int, stop: int) -> list[torch.Tensor]:
        """Per hidden layer, how far its units can move per unit norm of input change in columns
        ``start:stop`` (the constants of :meth:`certify_affine`); ``(n, 1)`` or ``()`` each. Kept
        while the weights are unchanged (their version counters), as during an update round."""
        names = self._relu_linears()[:-1]
        weights = [self.params.get((name, "weight")) for name in names]
        stamp = (start, stop, tuple(id(w) for w in weights), tuple(w._version for w in weights))
        cached = self.__dict__.get("_affine_reach_cache")
        if cached is not None and cached[0] == stamp:
            return cached[1]
        out, scale = [], None
        with torch.no_grad():
            for idx, w in enumerate(weights):
                w = w[..., start:stop] if idx == 0 else w
                row_max = w.norm(dim=-1).amax(-1)  # (n,) or ()
                if w.ndim == 3:
                    row_max = row_max.unsqueeze(-1)
                out.append(row_max if scale is None else scale * row_max)
                if idx + 1 < len(weights):  # (the last hidden layer's gain would bound nothing)
                    # ‖Δh_l‖ ≤ ‖W_l‖_F ‖Δh_{l-1}‖ (ReLU only shrinks it). The spectral norm would be
                    # tighter but costs an SVD per critic update; a looser bound only sends a few more
                    # samples through the exact re-evaluation, whose cost is mostly fixed.
                    gain = w.flatten(1).norm(dim=-1).unsqueeze(-1) if w.ndim == 3 else w.norm()
                    scale = gain if scale is None else scale * gain
        self.__dict__["_affine_reach_cache"] = (stamp, out)
        return out

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self._shared_plan is not None and len(inputs) == 1:
            x = inputs[0]
            if x.ndim >= 2 and x.shape[-2] == self.n_agents:
                if x.stride(-2) == 0:
                    # Identical rows (a centralised critic's joint vector): every agent's output is
                    # the same, so compute one row and expand it. The expand's backward sums the
                    # agents' gradients, as n identical rows would.
                    out = self._shared_forward(x.select(-2, 0))
                    return out.unsqueeze(-2).expand(*x.shape[:-2], self.n_agents, out.shape[-1])
                return self._shared_forward(x)
        if self._plan is None or len(inputs) != 1 or not self.supports_split:
            return super().forward(*inputs)
        x = inputs[0]
        if x.ndim < 2 or x.shape[-2] != self.n_agents:
            return super().forward(*inputs)
        # The whole input as one column block (identical rows: one matmul against every agent's
        # first layer at once), then the remaining layers as one baddbmm each.
        if x.stride(-2) == 0:
            return self.forward_from_first_layer(self.first_layer_block(x, 0, x.shape[-1], bias=True))
        # Agent-major from the first product on (the same products as above, whose first layer
        # hands over a transposed view of this one), so the first activation can overwrite it.
        h = self._agent_major_layers(self.first_layer_block(x, 0, x.shape[-1], bias=True, agent_major=True), owned=True)
        return h.transpose(0, 1).reshape(*x.shape[:-2], self.n_agents, h.shape[-1])


def _hidden_backward(g: torch.Tensor | None, weights: list[torch.Tensor], acts: list[type], outs: list[torch.Tensor],
                     *, first_product: torch.Tensor | None = None) -> torch.Tensor:
    """The cotangent ``g`` at a fused MLP's output carried back to its FIRST layer's pre-activation,
    by hand: through ``weights[-1]``, the last activation, ..., ``weights[1]``, the first activation.

    ``acts[l]`` is the l-th activation's class (ReLU or Tanh) and ``outs[l]`` its output — for ReLU
    its input serves as well: either is positive exactly where the input is. ``first_product``, if
    given, is ``g @ weights[-1]`` already (``g`` is then not used). Shared by
    :meth:`FusedMultiAgentMLP.relu_pass` and :meth:`FusedMultiAgentMLP.input_vjp`.
    """
    for idx in range(len(weights) - 1, 0, -1):
        if first_product is not None and idx == len(weights) - 1:
            g = first_product
        else:
            g = torch.matmul(g, weights[idx])
        out = outs[idx - 1]
        # ReLU's derivative is 0 at 0, as autograd's; tanh's is 1 − out².
        g = torch.ops.aten.threshold_backward(g, out, 0) if acts[idx - 1] is nn.ReLU else torch.ops.aten.tanh_backward(g, out)
    return g


@dataclass(frozen=True)
class ReluPass:
    """What :meth:`FusedMultiAgentMLP.relu_pass` returns, agent-major: ``value`` ``(n, B, 1)``,
    ``grad_pre`` (``∂value/∂pre``, ``(n, B, H)``; None from ``relu_pass(..., with_grad=False)``),
    ``activations`` (the hidden layers' ReLU outputs, ``(n, B, H_l)`` each) and ``min_abs`` (per
    hidden layer, ``min_k |z_k|`` of its pre-activation z, ``(n, B)``; None from
    ``relu_pass(..., with_min_abs=False)``)."""

    value: torch.Tensor
    grad_pre: torch.Tensor | None
    activations: list[torch.Tensor]
    min_abs: list[torch.Tensor] | None


@dataclass(frozen=True)
class GroupSpec:
    """What the module factories need to know about one group of agents.

    Attributes:
        n_agents: number of agents in the group.
        obs_dim: size of one agent's observation.
        action_spec: the group's action spec, a :class:`~torchrl.data.Bounded` of shape
            ``(n_agents, action_dim)``.
    """

    n_agents: int
    obs_dim: int
    action_spec: Bounded

    @property
    def action_dim(self) -> int:
        return int(self.action_spec.shape[-1])


def _check_group_spec(group: str, spec: GroupSpec) -> None:
    if not isinstance(spec, GroupSpec):
        raise ValueError(f"group {group!r}: expected a GroupSpec, got {type(spec).__name__}")
    if not isinstance(spec.action_spec, Bounded):
        raise ValueError(
            f"group {group!r}: deterministic actors need a Bounded (continuous box) action spec, "
            f"got {type(spec.action_spec).__name__}; use continuous actions"
        )
    if tuple(spec.action_spec.shape[:-1]) != (spec.n_agents,):
        raise ValueError(
            f"group {group!r}: action spec shape {tuple(spec.action_spec.shape)} does not start with "
            f"n_agents={spec.n_agents}"
        )


def group_specs(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    obs_key: str = "observation",
    action_key: str = "action",
) -> dict[str, GroupSpec]:
    """Per-group sizes and action specs, read from a multi-agent torchrl env or given directly.

    Args:
        env_or_specs: a torchrl env with a ``group_map`` (PettingZooWrapper, VmasEnv, or either
            wrapped in transforms), or a mapping ``group -> GroupSpec`` (returned checked, as a dict).

    Keyword Args:
        obs_key: leaf name of the observation read per group (default ``"observation"``).
        action_key: leaf name of the action per group (default ``"action"``).

    Returns:
        ``dict[group, GroupSpec]`` in the env's group order (the order joint vectors use).

    Raises:
        ValueError: on an env without groups, or a group without a bounded action / observation.

    Examples:
        >>> from torchrl.data import Bounded
        >>> specs = group_specs({"agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))})
        >>> specs["agent"].action_dim
        5
    """
    if isinstance(env_or_specs, Mapping):
        out = dict(env_or_specs)
        if not out:
            raise ValueError("env_or_specs must name at least one group")
        for g, spec in out.items():
            _check_group_spec(g, spec)
        return out
    group_map = _group_map(env_or_specs, action_key)
    if not group_map:
        raise ValueError(
            "env_or_specs must be a multi-agent torchrl env with a group_map (PettingZooWrapper, VmasEnv) "
            f"or a mapping group -> GroupSpec, got {type(env_or_specs).__name__}"
        )
    action_spec = env_or_specs.full_action_spec_unbatched
    obs_spec = env_or_specs.full_observation_spec_unbatched
    out = {}
    for g, agents in group_map.items():
        if (g, action_key) not in action_spec.keys(True, True):
            raise ValueError(f"group {g!r} has no ({g!r}, {action_key!r}) action in the env's action spec")
        if (g, obs_key) not in obs_spec.keys(True, True):
            raise ValueError(f"group {g!r} has no ({g!r}, {obs_key!r}) observation in the env's observation spec")
        obs = obs_spec[g, obs_key]
        if len(obs.shape) != 2:
            raise ValueError(f"group {g!r}: observation must be (n_agents, obs_dim), got shape {tuple(obs.shape)}")
        spec = GroupSpec(n_agents=len(agents), obs_dim=int(obs.shape[-1]), action_spec=action_spec[g, action_key])
        _check_group_spec(g, spec)
        out[g] = spec
    return out


def _group_map(env: Any, action_key: str) -> dict[str, list[str]] | None:
    """The env's group map; for a batched env (mpe2's SerialEnv), read from the action spec.

    A SerialEnv forwards unknown attributes to its sub-envs, which do not exist before it starts:
    ``group_map`` then recurses without end. Its specs are known without starting it, and the
    groups' sizes are all the factories need.
    """
    from torchrl.envs import TransformedEnv
    from torchrl.envs.batched_envs import BatchedEnvBase

    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    if not isinstance(base, BatchedEnvBase):
        return getattr(env, "group_map", None)
    spec = env.full_action_spec_unbatched
    out = {}
    for g in spec.keys():
        sub = spec[g]
        if isinstance(sub, Composite) and action_key in sub.keys():
            out[g] = [f"{g}_{i}" for i in range(sub[action_key].shape[0])]
    return out or None


def make_actors(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    share_params: bool = False,
    num_cells: Sequence[int] = (64, 64),
    activation_class: type[nn.Module] = nn.ReLU,
    obs_key: str = "observation",
    action_key: str = "action",
    device: torch.device | str | None = None,
) -> dict[str, TensorDictSequential]:
    """One deterministic actor per group: ``(g, obs_key)`` → MultiAgentMLP → tanh into the box → ``(g, action_key)``.

    Args:
        env_or_specs: see :func:`group_specs`.

    Keyword Args:
        share_params: one network for all agents of a group (default: one per agent, as in MADDPG).
        num_cells: hidden layer sizes (default 2×64, the paper's Table tab_para).
        activation_class: hidden activation (default ReLU, the paper's).
        obs_key: leaf name of the observation the actor reads.
        action_key: leaf name of the action it writes (the pre-squash output goes to
            ``(g, action_key + "_param")``).
        device: device of the parameters.

    Returns:
        ``dict[group, TensorDictSequential]`` in group order.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> actors = make_actors({"agent": GroupSpec(2, 10, Bounded(0.0, 1.0, (2, 5)))})
        >>> td = actors["agent"](TensorDict({("agent", "observation"): torch.randn(4, 2, 10)}, [4]))
        >>> a = td["agent", "action"]
        >>> a.shape, bool(((a >= 0) & (a <= 1)).all())
        (torch.Size([4, 2, 5]), True)
    """
    specs = group_specs(env_or_specs, obs_key=obs_key, action_key=action_key)
    num_cells = list(num_cells)
    if not num_cells or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in num_cells):
        raise ValueError(f"num_cells must be a non-empty sequence of positive integers, got {num_cells!r}")
    actors = {}
    for g, spec in specs.items():
        net = FusedMultiAgentMLP(
            n_agent_inputs=spec.obs_dim,
            n_agent_outputs=spec.action_dim,
            n_agents=spec.n_agents,
            centralized=False,
            share_params=share_params,
            depth=len(num_cells),
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
        )
        param_key = (g, action_key + "_param")
        actors[g] = TensorDictSequential(
            TensorDictModule(net, in_keys=[(g, obs_key)], out_keys=[param_key]),
            TanhModule(in_keys=[param_key], out_keys=[(g, action_key)], spec=spec.action_spec.to(device or "cpu")),
        )
    return actors


def make_exploration(
    env_or_specs: EnvBase | Mapping[str, GroupSpec],
    *,
    sigma_init: float = 0.1,
    sigma_end: float | None = None,
    annealing_num_steps: int = 1,
    action_key: str = "action",
    device: torch.device | str | None = None,
) -> dict[str, AdditiveGaussianModule]:
    """Additive Gaussian exploration per group, projected back into the action box.

    torchrl adds ``sigma · N(0, 1)`` to the action (an absolute scale, not relative to the box), so for
    mpe2's [0, 1] box ``sigma_init=0.1`` is 10 % of the range. Call ``module.step(frames)`` to anneal
    towards ``sigma_end`` (constant by default).

    Args:
        env_or_specs: see :func:`group_specs`.

    Keyword Args:
        sigma_init: initial noise scale.
        sigma_end: final noise scale (default: ``sigma_init``, no annealing).
        annealing_num_steps: steps from ``sigma_init`` to ``sigma_end``.
        action_key: leaf name of the action.
        device: device of the buffers.

    Returns:
        ``dict[group, AdditiveGaussianModule]``.
    """
    specs = group_specs(env_or_specs, action_key=action_key)
    sigma_end = sigma_init if sigma_end is None else sigma_end
    for name, v in (("sigma_init", sigma_init), ("sigma_end", sigma_end)):
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0:
            raise ValueError(f"{name} must be a number >= 0, got {v!r}")
    if sigma_end > sigma_init:
        raise ValueError(f"sigma_end ({sigma_end}) must be <= sigma_init ({sigma_init})")
    if isinstance(annealing_num_steps, bool) or not isinstance(annealing_num_steps, int) or annealing_num_steps < 1:
        raise ValueError(f"annealing_num_steps must be a positive integer, got {annealing_num_steps!r}")
    out = {}
    for g, spec in specs.items():
        full = Composite({g: Composite({action_key: spec.action_spec}, shape=(spec.n_agents,))})
        out[g] = AdditiveGaussianModule(
            spec=full,
            sigma_init=float(sigma_init),
            sigma_end=float(sigma_end),
            annealing_num_steps=annealing_num_steps,
            action_key=(g, action_key),
            device=device,
        )
    return out


class _DirectCollectorPolicy(TensorDictModuleBase):
    """The collector policy of :func:`make_actors` / :func:`make_exploration` modules, called directly.

    Computes what ``TensorDictSequential(actor_g, exploration_g, ...)`` computes, group by group in
    the same order, with the same module objects (shared parameters, the exploration module's live
    ``sigma``): the actor's network, then :class:`~torchrl.modules.TanhModule`'s map into the box
    (its own buffers, its formula), then the exploration module's noise as its ``_add_noise`` draws
    it (:func:`_additive_gaussian_noise`: the same ``torch.normal`` call, the projection as a clamp). What it skips is the per-call tensordict-module
    machinery (``dispatch``, skip-existing, ``TensorDict.from_any`` on every output, which looks
    for pandas on the import path each time): on CN's 2x64 actors that is about 3/4 of a policy call,
    and the collector makes one per env step. Built by :func:`make_collector_policy` only for the
    exact module layout it checks (:func:`_direct_layout`); tests/test_collector_policy.py checks it
    entry by entry against the sequential policy.
    """

    def __init__(self, groups: list[tuple[str, TensorDictSequential, Any]]) -> None:
        super().__init__()
        self.actors = nn.ModuleList([actor for _, actor, _ in groups])
        self.exploration = nn.ModuleList([explore for _, _, explore in groups if explore is not None])
        plan = []
        for _, actor, explore in groups:
            net_module, tanh = actor[0], actor[1]
            plan.append((net_module.in_keys[0], net_module.out_keys[0], tanh.out_keys[0], net_module.module, tanh,
                         *_tanh_bound_names(tanh), explore))
        self._plan = plan
        self.in_keys = [p[0] for p in plan]
        self.out_keys = [k for p in plan for k in (p[1], p[2])]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mode = exploration_type()
        noisy = mode is ExplorationType.RANDOM or mode is None  # AdditiveGaussianModule.forward's test
        for in_key, param_key, action_key, net, tanh, low_name, high_name, explore in self._plan:
            param = net(tensordict.get(in_key))
            tensordict.set(param_key, param)
            feature = _tanh_into_box(tanh, param, low_name, high_name)
            if explore is not None and noisy:
                feature = _additive_gaussian_noise(explore, feature)
            tensordict.set(action_key, feature)
        return tensordict


def _tanh_bound_names(tanh: TanhModule) -> tuple[str, str]:
    """The names of the buffers in which TanhModule keeps its one out key's box bounds."""
    out_key = tanh.out_keys[0]
    name = out_key if isinstance(out_key, str) else "_".join(out_key)
    return f"{name}_low", f"{name}_high"


def _tanh_into_box(tanh: TanhModule, param: torch.Tensor, low_name: str, high_name: str) -> torch.Tensor:
    """:class:`~torchrl.modules.TanhModule`'s forward for its one key (``clamp=False``, as
    :func:`_direct_layout` checks): tanh, then the affine map into ``[low, high]`` from its own buffers."""
    feature = param.tanh()
    if tanh.non_trivial:
        low, high = getattr(tanh, low_name), getattr(tanh, high_name)
        feature = low + (high - low) * (feature + 1) / 2
    return feature


def direct_actor_call(actor: Any, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(action, pre-squash output)`` of a :func:`make_actors` actor on its one input ``x``, computed
    as the module would (its network, then TanhModule's map) without the tensordict-module
    machinery; only for actors where :func:`direct_actor_keys` is not None."""
    net_module, tanh = actor[0], actor[1]
    param = net_module.module(x)
    return _tanh_into_box(tanh, param, *_tanh_bound_names(tanh)), param


def direct_actor_keys(actor: Any) -> tuple[Any, Any, Any] | None:
    """``(input key, pre-squash output key, action key)`` if ``actor`` has make_actors' exact layout
    (see :func:`_direct_layout`), so that :func:`direct_actor_call` computes what it computes; else None."""
    if not _direct_layout(actor, None):
        return None
    return actor[0].in_keys[0], actor[0].out_keys[0], actor[1].out_keys[0]


def _additive_gaussian_noise(module: AdditiveGaussianModule, action: torch.Tensor) -> torch.Tensor:
    """``AdditiveGaussianModule._add_noise`` with its projection written as the clamp it amounts to.

    The same ``torch.normal`` call on the module's live ``mean`` / ``std`` / ``sigma`` buffers, so the
    same draws. ``spec.project`` is ``val if spec.is_in(val) else clamp(val, low, high)``, and the
    clamp leaves an in-box value unchanged, so the clamp alone gives the same tensor values; the
    ``is_in`` test it saves (shape broadcasting, two reductions, a sync) costs more than the clamp.
    """
    spec = module.spec[module.action_key]
    mean = module.mean.expand(action.shape)
    std = module.std.expand(action.shape)
    if not mean.dtype.is_floating_point:
        mean = mean.to(torch.get_default_dtype())
    if not std.dtype.is_floating_point:
        std = std.to(torch.get_default_dtype())
    noise = torch.normal(mean=mean, std=std)
    if noise.device != action.device:
        noise = noise.to(action.device)
    action = action + noise * module.sigma
    low, high = spec._get_space_bounds(action.device)
    return torch.clamp(action, low.expand_as(action), high.expand_as(action))


def _no_hooks(module: nn.Module) -> bool:
    return not (module._forward_hooks or module._forward_pre_hooks)


def _direct_layout(actor: Any, explore: Any) -> bool:
    """Whether ``actor`` is make_actors' ``TensorDictSequential(TensorDictModule(net), TanhModule)`` and
    ``explore`` (or ``None``) make_exploration's AdditiveGaussianModule on its action, all unhooked."""
    if type(actor) is not TensorDictSequential or len(actor.module) != 2 or not _no_hooks(actor):
        return False
    net_module, tanh = actor[0], actor[1]
    if (type(net_module) is not TensorDictModule or type(tanh) is not TanhModule or not _no_hooks(net_module)
            or not _no_hooks(tanh) or not _no_hooks(net_module.module)):
        return False
    if (len(net_module.in_keys) != 1 or len(net_module.out_keys) != 1 or net_module.method is not None
            or net_module.method_kwargs or net_module._kwargs is not None or net_module.inplace is not True
            or actor._select_before_return or actor.inplace not in (None, True)):
        return False
    if list(tanh.in_keys) != list(net_module.out_keys) or len(tanh.out_keys) != 1 or tanh.clamp:
        return False
    if explore is None:
        return True
    return (type(explore) is AdditiveGaussianModule and _no_hooks(explore) and not explore.safe
            and explore.action_key == tanh.out_keys[0] and explore.spec is not None
            and isinstance(explore.spec[explore.action_key], Bounded))


def make_collector_policy(
    actors: Mapping[str, TensorDictModule],
    exploration: Mapping[str, Any] | None = None,
) -> TensorDictModuleBase:
    """The policy a collector runs: every group's actor, then that group's exploration module.

    Under ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the exploration modules are
    no-ops, so the same object serves for evaluation. For the modules :func:`make_actors` and
    :func:`make_exploration` build, the result computes the same entries as a
    :class:`~tensordict.nn.TensorDictSequential` of them, with the same random draws, without the
    per-call tensordict-module overhead (see ``_DirectCollectorPolicy``); for any other modules it is
    that TensorDictSequential.

    Args:
        actors: ``dict[group, actor]`` from :func:`make_actors` (their parameters are shared, not copied:
            optimiser steps on the loss's actor parameters reach this policy).
        exploration: ``dict[group, module]`` from :func:`make_exploration`, or ``None`` for a purely
            deterministic policy.

    Returns:
        a tensordict module over all groups, reading ``(g, obs_key)`` and writing ``(g, "action")``
        (and the pre-squash ``(g, "action_param")``).
    """
    if not actors:
        raise ValueError("actors must contain at least one group")
    exploration = {} if exploration is None else exploration
    unknown = set(exploration) - set(actors)
    if unknown:
        raise ValueError(f"exploration has groups {sorted(unknown)} that have no actor; actors: {sorted(actors)}")
    groups = [(g, actors[g], exploration.get(g)) for g in actors]
    if all(_direct_layout(actor, explore) for _, actor, explore in groups):
        return _DirectCollectorPolicy(groups)
    return TensorDictSequential(*[m for _, actor, explore in groups for m in (actor, explore) if m is not None])
