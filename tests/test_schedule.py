"""The update schedule (openai/maddpg's) and the state-adversary probes of the training loop."""

from __future__ import annotations

import pytest

from torchrl_mgspa.training.schedule import update_rounds_due


def test_rounds_due_follow_openai_maddpg():
    # openai/maddpg: update when len(buffer) >= 1024 * 25 and train_step % 100 == 0 (train_step = frames).
    def reference(frames, warmup, every):
        return sum(1 for t in range(1, frames + 1) if t >= warmup and t % every == 0)

    for frames, warmup, every in [(0, 0, 100), (99, 0, 100), (100, 0, 100), (25_599, 25_600, 100),
                                  (25_600, 25_600, 100), (25_650, 25_625, 100), (1_000, 250, 50),
                                  (1_013, 260, 7), (250_000, 25_600, 100)]:
        assert update_rounds_due(frames, warmup_frames=warmup, frames_per_update=every) == reference(frames, warmup, every)
    # 10,000 episodes of 25 steps at the paper's settings: 2,245 rounds, not 2,500.
    assert update_rounds_due(250_000, warmup_frames=25_600, frames_per_update=100) == 2245


@pytest.mark.parametrize("kw, match", [
    (dict(frames=-1, warmup_frames=0, frames_per_update=1), "frames must be"),
    (dict(frames=1, warmup_frames=0, frames_per_update=0), "frames_per_update must be"),
    (dict(frames=1, warmup_frames=1.5, frames_per_update=1), "warmup_frames must be"),
])
def test_rounds_due_refuses_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        update_rounds_due(kw.pop("frames"), **kw)


def test_trainer_makes_no_catch_up_burst_and_logs_probes(tmp_path):
    from torchrl_mgspa.loggers.reader import read_mcap
    from torchrl_mgspa.training import TrainConfig
    from torchrl_mgspa.training.trainer import PROBE_ROWS, PROBE_TOPIC, Trainer

    cfg = TrainConfig(algo="rmaac", scenario="cn", episodes=50, warmup_frames=1_000, batch_size=16, iterations=1,
                      frames_per_update=100, hidden=16, buffer_size=2_000, save_buffer=False, checkpoint_every=0)
    summary = Trainer(cfg, tmp_path / "run").run()
    # 50 episodes x 25 frames = 1,250 frames: rounds at frames 1,000, 1,100 and 1,200 only.
    assert summary["update_rounds"] == update_rounds_due(1_250, warmup_frames=1_000, frames_per_update=100) == 3
    log = read_mcap(tmp_path / "run" / "log.mcap")
    assert [u["frames"] for u in log.records("/train/update")] == [1_000, 1_100, 1_200]
    probes = log.records(PROBE_TOPIC)
    # The probe set fills after PROBE_ROWS frames (one env: a frame is a row); then one probe per episode.
    first = -(-PROBE_ROWS // cfg.max_steps)
    assert [p["episode"] for p in probes] == list(range(first, cfg.episodes + 1))
    assert probes[0]["groups"]["agent"]["sign_flip_share"] is None
    for p in probes:
        g = p["groups"]["agent"]
        assert 0.0 <= g["mean_ratio"] <= 1.0 and 0.0 <= g["saturated_share"] <= 1.0
    assert all(0.0 <= p["groups"]["agent"]["sign_flip_share"] <= 1.0 for p in probes[1:])


def test_probe_counts_saturation_and_sign_flips():
    import torch

    from torchrl_mgspa.modules.adversary import StateAdversary
    from torchrl_mgspa.perturbations import PerturbationSet
    from torchrl_mgspa.training.diagnostics import probe_state_adversaries

    torch.manual_seed(0)
    adv = StateAdversary(PerturbationSet(0.5), group="agent", n_agents=2, obs_dim=3)
    s = {"agent": torch.randn(64, 2, 3)}
    rec, signs = probe_state_adversaries({"agent": adv}, s)
    b = adv.deterministic_perturbation(s["agent"])
    assert rec["agent"]["mean_ratio"] == pytest.approx(float((b.abs() / 0.5).mean()), rel=1e-6)
    assert rec["agent"]["sign_flip_share"] is None
    # Flip the last layer: every b changes sign, and a huge scale saturates every feature.
    with torch.no_grad():
        last = [p for n, p in adv.named_parameters() if n.endswith("weight")][-1]
        last.mul_(-1e4)
        [p for n, p in adv.named_parameters() if n.endswith("bias")][-1].zero_()
    rec2, _ = probe_state_adversaries({"agent": adv}, s, signs)
    assert rec2["agent"]["saturated_share"] > 0.99 and rec2["agent"]["mean_ratio"] > 0.99
    assert rec2["agent"]["sign_flip_share"] > 0.9
