"""RowPackedTensorStorage stores and returns exactly what LazyTensorStorage does, with one row per transition."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_mgspa.training.packed_storage import RowPackedTensorStorage


def _batch(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        ("agent", "observation"): torch.randn(n, 3, 5, generator=g),
        ("agent", "action"): torch.rand(n, 3, 2, generator=g),
        ("next", "agent", "reward"): torch.randn(n, 3, 1, generator=g),
        ("next", "agent", "done"): torch.rand(n, 3, 1, generator=g) > 0.5,
        ("next", "done"): torch.rand(n, 1, generator=g) > 0.5,
        "step": torch.randint(0, 100, (n,), generator=g),
        "scalar": torch.randn(n, generator=g),
    }, [n])
    td["agent"].batch_size = [n, 3]
    td["next", "agent"].batch_size = [n, 3]
    return td


def _buffer(storage_cls, size: int) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=storage_cls(size), sampler=RandomSampler(), batch_size=16)


def _assert_same(a: TensorDict, b: TensorDict) -> None:
    # Bit for bit on purpose: a storage only copies (no arithmetic, so no CPU rounds differently), and
    # any lost bit (a cast through another dtype, a row read from the wrong place) is a bug.
    assert a.batch_size == b.batch_size
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), key
    for key in a.keys(True):
        if isinstance(a.get(key), TensorDict):
            assert a.get(key).batch_size == b.get(key).batch_size, key


def test_samples_equal_lazy_tensor_storage_across_wrap_around():
    ref, packed = _buffer(LazyTensorStorage, 50), _buffer(RowPackedTensorStorage, 50)
    for k in range(4):  # 4 x 20 writes into 50 slots: the cursor wraps
        data = _batch(20, k)
        ref.extend(data.clone())
        packed.extend(data.clone())
        for s in range(3):
            torch.manual_seed(100 * k + s)
            a = ref.sample()
            torch.manual_seed(100 * k + s)
            _assert_same(a, packed.sample())
    _assert_same(ref.storage.get(torch.arange(50)), packed.storage.get(torch.arange(50)))


def test_entries_are_views_of_one_row_per_dtype():
    rb = _buffer(RowPackedTensorStorage, 40)
    rb.extend(_batch(8, 0))
    st = rb.storage._storage
    floats = [st.get(k) for k in st.keys(True, True) if st.get(k).dtype == torch.float32]
    bools = [st.get(k) for k in st.keys(True, True) if st.get(k).dtype == torch.bool]
    assert len(floats) == 4 and len(bools) == 2
    for group in (floats, bools):
        ptrs = {t.untyped_storage().data_ptr() for t in group}
        assert len(ptrs) == 1, "entries of one dtype must share one tensor"
        width = sum(t[0].numel() for t in group)
        assert all(t.stride(0) == width for t in group), "one row per transition"
    # same bytes as LazyTensorStorage would allocate
    ref = _buffer(LazyTensorStorage, 40)
    ref.extend(_batch(8, 0))
    nbytes = lambda s: sum(t.numel() * t.element_size() for t in s.values(True, True))  # noqa: E731
    assert nbytes(st) == nbytes(ref.storage._storage)


def test_state_dict_round_trip_and_tensor_storage_fallback():
    rb = _buffer(RowPackedTensorStorage, 30)
    rb.extend(_batch(25, 1))
    fresh = _buffer(RowPackedTensorStorage, 30)
    fresh.load_state_dict(rb.state_dict())
    _assert_same(rb.storage.get(torch.arange(25)), fresh.storage.get(torch.arange(25)))
    # plain tensors are stored as LazyTensorStorage stores them
    st = RowPackedTensorStorage(10)
    st.set(torch.arange(4), torch.randn(4, 3))
    assert st._storage.shape == (10, 3) and st._storage.is_contiguous()


@pytest.mark.parametrize("algo", ["maddpg", "rmaac"])
def test_trainer_buffer_is_row_packed(tmp_path, algo):
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import Trainer

    cfg = TrainConfig(algo=algo, scenario="cn", episodes=2, warmup_frames=10_000, batch_size=8, hidden=8,
                      buffer_size=200, checkpoint_every=0, save_buffer=False)
    tr = Trainer(cfg, tmp_path / "run")
    tr.run()
    assert isinstance(tr.buffer.storage, RowPackedTensorStorage)
    st = tr.buffer.storage._storage
    floats = {st.get(k).untyped_storage().data_ptr() for k in st.keys(True, True) if st.get(k).dtype == torch.float32}
    assert len(floats) == 1
