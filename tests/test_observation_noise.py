"""MADDPG trained on s + N(0, σ²I) (``observation_noise``, benchmark method MA-noise): f2's noise without
the state adversaries' b. The actors read the noisy observation, the critics the true one; the option is
refused where it has no meaning."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_mgspa.cli import build_parser, main
from torchrl_mgspa.cli.train import config_from_args
from torchrl_mgspa.training import TrainConfig
from torchrl_mgspa.training.build import build_components

TINY = dict(scenario="cn", episodes=2, warmup_frames=25, batch_size=8, buffer_size=500, iterations=1, hidden=8)


def test_config_validation_and_old_configs():
    assert TrainConfig().observation_noise == 0.0
    with pytest.raises(ValueError, match="observation_noise"):
        TrainConfig(algo="maddpg", observation_noise=-1.0)
    with pytest.raises(ValueError, match="observation_noise=1.0 is for the algorithms without state adversaries"):
        TrainConfig(algo="rmaac", observation_noise=1.0)
    cfg = TrainConfig(algo="m3ddpg", observation_noise=0.5)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    data = TrainConfig(algo="maddpg").to_dict()
    del data["observation_noise"]  # a config.json written before the option existed
    assert TrainConfig.from_dict(data).observation_noise == 0.0


def test_cli_flag_maps_to_the_field_and_bad_input_exits_2(tmp_path, capsys):
    parser = build_parser()
    args = parser.parse_args(["train", "--algo", "maddpg", "--observation-noise", "1"])
    assert config_from_args(args).observation_noise == 1.0
    rc = main(["train", "--algo", "rmaac", "--observation-noise", "1", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "observation_noise" in err[0]
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("sigma", [0.0, 1.0])
def test_actors_read_noisy_observations_and_critics_the_true_ones(sigma):
    torch.manual_seed(0)
    parts = build_components(TrainConfig(algo="maddpg", observation_noise=sigma, **TINY))
    td = parts.env.rollout(200, break_when_any_done=False)
    noise = td.get(("agent", "observation")) - td.get(("agent", "true_observation"))
    if sigma == 0:
        assert torch.equal(noise, torch.zeros_like(noise))
    else:
        mask = parts.psets["agent"].mask
        moved = noise if mask is None else noise[..., mask.bool()]
        assert moved.std().item() == pytest.approx(sigma, rel=0.05) and abs(moved.mean().item()) < 0.05
    # The critic's input is the true observation: its key, not the noisy one (docs/design.md's layout).
    assert ("agent", "true_observation") in parts.loss.in_keys and ("agent", "observation") in parts.loss.in_keys
