"""The ε-sets and f1..f6: bounds (property-based), masks, projection, gradients, statistics, seeds, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats

from torchrl_mgspa.perturbations import (
    PerturbationSet,
    fixed_gaussian,
    gaussian,
    laplace,
    linear,
    uniform,
    validate_sigma,
)

SETTINGS = settings(max_examples=60, deadline=None)


@st.composite
def cases(draw):
    """(pset, raw, s): a random set (norm, scalar or per-agent ε, optional mask) and inputs of any magnitude."""
    n = draw(st.integers(1, 4))
    d = draw(st.integers(1, 7))
    batch = draw(st.integers(1, 3))
    norm = draw(st.sampled_from(["linf", "l2"]))
    per_agent = draw(st.booleans())
    eps_el = st.floats(1e-3, 10.0, allow_nan=False, allow_infinity=False)
    eps = draw(st.lists(eps_el, min_size=n, max_size=n)) if per_agent else draw(eps_el)
    mask = None
    if draw(st.booleans()):
        mask = draw(arrays(np.bool_, (d,)))
        if not mask.any():
            mask[draw(st.integers(0, d - 1))] = True
    pset = PerturbationSet(eps, norm=norm, mask=None if mask is None else torch.as_tensor(mask),
                           n_agents=n, obs_dim=d)
    big = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=32)
    raw = torch.as_tensor(draw(arrays(np.float32, (batch, n, d), elements=big)))
    s = torch.as_tensor(draw(arrays(np.float32, (batch, n, d), elements=st.floats(-100, 100, width=32))))
    return pset, raw, s


def _eps_rows(pset, like):
    eps = pset.epsilon
    return eps.unsqueeze(-1) if eps.ndim == 1 else eps.expand(like.shape[-2]).unsqueeze(-1)


def _size(pset, b):
    return b.abs().amax(-1) if pset.norm == "linf" else b.norm(dim=-1)


@SETTINGS
@given(cases())
def test_squash_lies_in_the_set_and_respects_the_mask(case):
    pset, raw, _ = case
    b = pset.squash(raw)
    assert torch.isfinite(b).all()
    assert (_size(pset, b) <= _eps_rows(pset, b).squeeze(-1) * (1 + 1e-6) + 1e-6).all()
    assert pset.contains(b).all()
    if pset.mask is not None:
        assert (b[..., ~pset.mask] == 0).all()


@SETTINGS
@given(cases())
def test_f1_perturbed_observation_within_epsilon_and_masked_features_untouched(case):
    pset, raw, s = case
    s_tilde = linear(s, pset.squash(raw), mask=pset.mask)
    delta = s_tilde.double() - s.double()
    # Float32 rounding of s + b adds at most ~|s|·2^-23 per feature on top of ε.
    slack = 1e-6 + s.abs().amax().double() * 2.0**-22 * (math.sqrt(s.shape[-1]) if pset.norm == "l2" else 1.0)
    size = delta.abs().amax(-1) if pset.norm == "linf" else delta.norm(dim=-1)
    assert (size <= _eps_rows(pset, s).squeeze(-1).double() + slack).all()
    if pset.mask is not None:
        assert torch.equal(s_tilde[..., ~pset.mask], s[..., ~pset.mask])


@SETTINGS
@given(cases())
def test_project_is_inside_and_idempotent_and_fixes_inside_points(case):
    pset, raw, _ = case
    p = pset.project(raw)
    assert pset.contains(p).all()
    torch.testing.assert_close(pset.project(p), p, rtol=1e-5, atol=1e-6)
    inside = pset.squash(raw) * 0.5
    torch.testing.assert_close(pset.project(inside), inside, rtol=1e-5, atol=1e-6)
    if pset.mask is not None:
        assert (p[..., ~pset.mask] == 0).all()


@SETTINGS
@given(cases())
def test_project_is_the_nearest_point(case):
    # Euclidean projection: no other point of the set (here: random points squashed in) is closer.
    pset, raw, _ = case
    raw = raw.clamp(-50, 50)
    p = pset.project(raw)
    others = pset.squash(torch.randn(16, *raw.shape) * 3)
    assert ((raw - p).norm(dim=-1) <= (raw - others).norm(dim=-1) + 1e-4).all()


def test_contains_detects_points_outside():
    pset = PerturbationSet([0.1, 1.0], n_agents=2, norm="linf")
    b = torch.tensor([[0.2, 0.0], [0.9, -0.9]])
    assert pset.contains(b).tolist() == [False, True]
    l2 = PerturbationSet(1.0, norm="l2")
    assert l2.contains(torch.tensor([[0.8, 0.8]])).tolist() == [False]  # inside the box, outside the ball
    masked = PerturbationSet(1.0, mask=[True, False], obs_dim=2)
    assert masked.contains(torch.tensor([[0.1, 0.1]])).tolist() == [False]  # moves a frozen feature


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_squash_keeps_gradient_where_clipping_kills_it(norm):
    pset = PerturbationSet(0.5, norm=norm)
    raw = torch.full((1, 1, 4), 3.0, requires_grad=True)  # far outside the set
    pset.squash(raw).sum().backward()
    assert raw.grad.abs().min() > 0
    raw2 = raw.detach().clone().requires_grad_()
    raw2.clamp(-0.5, 0.5).sum().backward()  # the public code's clip: zero gradient
    assert raw2.grad.abs().max() == 0


def test_gradient_reaches_b_through_f1_and_f2():
    s = torch.randn(4, 2, 3)
    for f in (lambda b: linear(s, b), lambda b: gaussian(s, b, sigma=0.3)):
        b = torch.zeros(4, 2, 3, requires_grad=True)
        (f(b) ** 2).sum().backward()
        assert b.grad is not None and b.grad.abs().sum() > 0


# ---------------------------------------------------------------- distributions of f2, f4, f5, f6
N = 40_000


def _ks(sample, dist):
    return stats.kstest(sample.flatten().double().numpy(), dist.cdf).pvalue


def test_f5_fixed_gaussian_is_normal_with_sigma():
    s = torch.full((N, 1, 1), 3.0)
    noise = fixed_gaussian(s, sigma=0.7, generator=torch.Generator().manual_seed(0)) - 3.0
    assert abs(noise.mean()) < 0.02 and abs(noise.std() - 0.7) < 0.02
    assert _ks(noise, stats.norm(0, 0.7)) > 1e-3
    assert _ks(noise, stats.laplace(0, 0.7 / math.sqrt(2))) < 1e-6  # same variance, wrong shape: rejected


def test_f4_uniform_is_uniform_on_minus_eps_eps_per_agent():
    eps = torch.tensor([0.1, 2.0])
    s = torch.zeros(N, 2, 1)
    noise = uniform(s, eps, generator=torch.Generator().manual_seed(0))
    for i, e in enumerate(eps.tolist()):
        x = noise[:, i]
        assert x.abs().max() <= e
        assert x.abs().max() > 0.99 * e
        assert abs(x.std() - e / math.sqrt(3)) < 0.02 * e
        assert _ks(x, stats.uniform(-e, 2 * e)) > 1e-3
        assert _ks(x, stats.norm(0, e / math.sqrt(3))) < 1e-6


def test_f6_laplace_is_centred_on_b_with_scale():
    b = torch.tensor([[0.3], [-1.0]]).expand(N, 2, 1)
    s = torch.zeros(N, 2, 1)
    out = laplace(s, b, scale=0.5, generator=torch.Generator().manual_seed(0))
    for i, loc in enumerate([0.3, -1.0]):
        x = out[:, i]
        assert abs(x.median() - loc) < 0.02
        assert abs((x - loc).abs().mean() - 0.5) < 0.02  # E|X - b| = scale
        assert _ks(x, stats.laplace(loc, 0.5)) > 1e-3
        assert _ks(x, stats.norm(loc, 0.5 * math.sqrt(2))) < 1e-6


def test_f2_gaussian_is_centred_on_b_with_sigma():
    b = torch.full((N, 1, 1), 0.4)
    out = gaussian(torch.ones(N, 1, 1), b, sigma=0.2, generator=torch.Generator().manual_seed(0)) - 1.0
    assert abs(out.mean() - 0.4) < 0.01 and abs(out.std() - 0.2) < 0.01
    assert _ks(out, stats.norm(0.4, 0.2)) > 1e-3
    torch.testing.assert_close(gaussian(torch.ones(3, 1, 1), b[:3], sigma=0.0), 1.0 + b[:3])


def test_noise_respects_the_mask():
    mask = torch.tensor([True, False, True])
    s = torch.randn(100, 2, 3)
    g = torch.Generator().manual_seed(0)
    for out in (fixed_gaussian(s, mask=mask, generator=g), uniform(s, 0.5, mask=mask, generator=g),
                laplace(s, torch.zeros_like(s), mask=mask, generator=g),
                gaussian(s, torch.ones_like(s), mask=mask, generator=g)):
        assert torch.equal(out[..., 1], s[..., 1])
        assert (out[..., mask] != s[..., mask]).all()


def test_same_seed_same_noise():
    s = torch.zeros(50, 2, 3)
    for f in (lambda g: fixed_gaussian(s, generator=g), lambda g: uniform(s, 0.3, generator=g),
              lambda g: laplace(s, s, generator=g), lambda g: gaussian(s, s, sigma=2.0, generator=g)):
        a = f(torch.Generator().manual_seed(4))
        torch.testing.assert_close(a, f(torch.Generator().manual_seed(4)))
        assert (a - f(torch.Generator().manual_seed(5))).abs().max() > 1e-3


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(epsilon=0.0), "epsilon must be finite and > 0"),
        (dict(epsilon=-1.0), "epsilon must be finite and > 0"),
        (dict(epsilon=float("nan")), "epsilon must be finite and > 0"),
        (dict(epsilon=float("inf")), "epsilon must be finite and > 0"),
        (dict(epsilon=[0.1, -0.1], n_agents=2), "epsilon must be finite and > 0"),
        (dict(epsilon=[[0.1]]), "epsilon must be a scalar or one value per agent"),
        (dict(epsilon=[0.1, 0.2]), "per-agent epsilon needs n_agents"),
        (dict(epsilon=[0.1, 0.2], n_agents=3), r"per-agent epsilon has 2 values.*n_agents=3"),
        (dict(epsilon=0.1, norm="l1"), r"norm must be one of \('linf', 'l2'\)"),
        (dict(epsilon=0.1, mask=[True, False]), "mask needs obs_dim"),
        (dict(epsilon=0.1, mask=[True, False], obs_dim=3), r"mask must have shape \(3,\)"),
        (dict(epsilon=0.1, mask=[[True, False]] * 3, obs_dim=2, n_agents=2), r"mask must have shape"),
        (dict(epsilon=0.1, mask=[False, False], obs_dim=2), "mask must allow at least one"),
    ],
)
def test_bad_set_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PerturbationSet(**kwargs)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "x", None])
def test_bad_sigma(bad):
    with pytest.raises(ValueError, match="sigma"):
        validate_sigma(bad)
    with pytest.raises(ValueError, match="sigma"):
        fixed_gaussian(torch.zeros(2, 1, 1), sigma=bad)
    with pytest.raises(ValueError, match="scale"):
        laplace(torch.zeros(2, 1, 1), torch.zeros(2, 1, 1), scale=bad)


def test_check_obs_names_sizes():
    pset = PerturbationSet([0.1, 0.2], n_agents=2, obs_dim=4)
    with pytest.raises(ValueError, match=r"has 5 features.*obs_dim=4"):
        pset.check_obs(torch.zeros(3, 2, 5))
    with pytest.raises(ValueError, match=r"n_agents=2"):
        pset.check_obs(torch.zeros(3, 3, 4))
    pset.check_obs(torch.zeros(3, 2, 4))
