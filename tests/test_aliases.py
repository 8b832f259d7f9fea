"""AliasedEntries: a copy of an entry is stored once, given back in every sample, and never dropped if it differs."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_mgspa.training.trainer as trainer_mod
from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.aliases import AliasedEntries
from torchrl_mgspa.training.trainer import Trainer

ALIASES = {("a", "copy"): ("a", "obs"), ("next", "a", "copy"): ("next", "a", "obs")}


def _data(n=6):
    x = torch.randn(n, 2, 3)
    y = torch.randn(n, 2, 3)
    return TensorDict({("a", "obs"): x, ("a", "copy"): x.clone(), ("next", "a", "obs"): y,
                       ("next", "a", "copy"): y.clone(), "r": torch.randn(n, 1)}, [n])


def test_a_copy_is_stored_once_and_returned_in_every_sample():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), batch_size=4, transform=AliasedEntries(ALIASES))
    data = _data()
    rb.extend(data)
    stored = set(rb.storage._storage.keys(True, True))
    assert ("a", "copy") not in stored and ("next", "a", "copy") not in stored and ("a", "obs") in stored
    assert ("a", "copy") in data.keys(True, True)  # the caller's data is not modified
    s = rb.sample()
    for alias, source in ALIASES.items():
        assert s.get(alias) is s.get(source)
    # the stored rows are the data's rows
    idx = s["index"]
    assert torch.equal(s["a", "copy"], data["a", "obs"][idx]) and torch.equal(s["next", "a", "copy"], data["next", "a", "obs"][idx])


def test_an_entry_that_is_not_a_copy_is_refused_and_nothing_is_stored():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), batch_size=2, transform=AliasedEntries(ALIASES))
    data = _data()
    data["next", "a", "copy"][3, 1, 2] += 1e-6
    with pytest.raises(ValueError, match=r"not a copy of \('next', 'a', 'obs'\)"):
        rb.extend(data)
    assert len(rb) == 0


def test_data_without_the_aliases_is_stored_as_is_and_bad_maps_are_refused():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), batch_size=2, transform=AliasedEntries(ALIASES))
    rb.extend(_data().exclude(("a", "copy"), ("next", "a", "copy")))
    assert rb.sample()["a", "copy"].shape == (2, 2, 3)
    with pytest.raises(ValueError, match="at least one"):
        AliasedEntries({})
    with pytest.raises(ValueError, match="both an alias and a source"):
        AliasedEntries({"x": "y", "y": "z"})


def _toy(algo, **kw):
    base = dict(algo=algo, scenario="cn", episodes=6, warmup_frames=50, batch_size=32, iterations=2, hidden=16,
                buffer_size=1000, checkpoint_every=0, frames_per_update=25)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("algo", ["maddpg", "m3ddpg"])
def test_clean_runs_store_true_observations_once_and_train_identically(tmp_path, monkeypatch, algo):
    """Without state perturbation the run's buffer holds no true_observation, and the run (losses,
    parameters, rewards) is the same as one that stores it."""
    t = Trainer(_toy(algo), tmp_path / "aliased")
    aliases = t.buffer._transform[0].aliases
    assert set(aliases) == {("agent", "true_observation"), ("next", "agent", "true_observation")}
    t.run()
    stored = set(t.buffer.storage._storage.keys(True, True))
    assert not any("true_observation" in k for k in stored)
    assert ("agent", "true_observation") in t.buffer.sample().keys(True, True)
    monkeypatch.setattr(trainer_mod, "stored_aliases", lambda env, keys: {})
    plain = Trainer(_toy(algo), tmp_path / "plain")
    assert plain.buffer._transform is None or not len(plain.buffer._transform)
    plain.run()
    assert ("agent", "true_observation") in plain.buffer.storage._storage.keys(True, True)
    for (k, a), (_, b) in zip(t.parts.loss.state_dict().items(), plain.parts.loss.state_dict().items()):
        assert torch.equal(a, b), k
    assert t.summary()["recent_mean_reward"] == plain.summary()["recent_mean_reward"]


def test_perturbed_runs_store_both_observations(tmp_path):
    t = Trainer(_toy("rmaac", episodes=3), tmp_path / "rmaac")
    assert t.buffer._transform is None or not len(t.buffer._transform)
