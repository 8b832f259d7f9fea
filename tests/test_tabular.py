"""Finite MG-SPAs: validation, the paper's two-player game, and the torchrl env over them."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_mgspa.envs.tabular import TabularMGSPA, TabularMGSPAEnv, two_player_game


def _small_game(**overrides):
    kw = dict(
        reward=np.zeros((1, 2, 2, 2)),
        transition=np.full((2, 2, 2, 2), 0.5),
        perturbation=(np.array([[0, 1], [1, 0]]),),
        action_sizes=(2,),
        perturbation_sizes=(2,),
    )
    kw.update(overrides)
    return TabularMGSPA(**kw)


def test_two_player_rewards_and_main_text_transition():
    g = two_player_game()
    r = g.reward[0].reshape(2, 2, 2, 4)[..., 0]  # (s, a1, a2) at b = 0
    assert r[0].tolist() == [[1, 0], [0, 1]]  # s0: reward iff actions match
    assert r[1].tolist() == [[0, 1], [1, 0]]  # s1: reward iff actions differ
    p = g.transition.reshape(2, 2, 2, 4, 2)[..., 0, :]
    for s in range(2):
        for a1 in range(2):
            for a2 in range(2):
                rewarded = r[s, a1, a2] == 1
                # main text: the state switches only when the players get the reward
                assert p[s, a1, a2, 1 - s] == (1.0 if rewarded else 0.0)
                # the appendix's table, read literally: p(s1 | s, a) = 1 iff a1 == a2, in either state
                assert p[s, a1, a2, 1] == float(a1 == a2)
    # perturbations play no part in rewards or transitions of this game
    full = g.transition.reshape(2, 4, 4, 2)
    assert np.array_equal(full, np.broadcast_to(full[:, :, :1], full.shape))
    assert g.shared_reward


def test_epsilon_controls_the_adversaries_power():
    assert two_player_game(epsilon=1.0).allowed[0].tolist() == [[True, True], [True, True]]
    assert two_player_game(epsilon=0.0).allowed[0].tolist() == [[True, False], [True, False]]
    with pytest.raises(ValueError, match="epsilon"):
        two_player_game(epsilon=-0.1)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(transition=np.full((2, 2, 2, 2), 0.4)), "sums to"),
        (dict(transition=np.full((2, 2, 2, 3), 1 / 3)), "transition must have shape"),
        (dict(reward=np.zeros((1, 2, 3, 2))), "reward must have shape"),
        (dict(perturbation=(np.array([[0, 0], [1, 0]]),)), "bijection"),
        (dict(perturbation=(np.array([[0, 2], [1, 0]]),)), "outside"),
        (dict(perturbation=(np.array([[0.0, 1.0], [1.0, 0.0]]),)), "integer"),
        (dict(allowed=(np.array([[True, False], [False, False]]),)), "allows no perturbation"),
        (dict(perturbation_sizes=(2, 2)), "exactly one state adversary"),
        (dict(gamma=1.0), "gamma"),
        (dict(reward=np.full((1, 2, 2, 2), np.nan)), "finite"),
    ],
)
def test_invalid_games_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        _small_game(**overrides)


def test_negative_probabilities_refused():
    p = np.full((2, 2, 2, 2), 0.5)
    p[0, 0, 0] = [1.5, -0.5]
    with pytest.raises(ValueError, match="negative"):
        _small_game(transition=p)


def test_env_specs_and_perturbed_observations_follow_f():
    g = two_player_game()
    env = TabularMGSPAEnv(g, seed=0, adversary_policy=np.full((2, 2, 2), 0.5))
    check_env_specs(env)
    td = env.rollout(200, break_when_any_done=False)
    true = td["agents", "true_observation"].argmax(-1)
    b = td["agents", "perturbation"].argmax(-1)
    obs = td["agents", "observation"].argmax(-1)
    assert torch.equal(obs, true ^ b)  # f(s, 1) flips, f(s, 0) keeps
    assert 0.3 < b.float().mean() < 0.7  # the adversary policy is actually used
    # the reward is the game's shared reward of the true state and the actions taken
    a = td["agents", "action"].argmax(-1)
    s = true[:, 0]
    success = torch.where(s == 0, a[:, 0] == a[:, 1], a[:, 0] != a[:, 1]).float()
    assert torch.equal(td["next", "agents", "reward"][..., 0], success[:, None].expand(-1, 2))
    # episodes are truncated after max_steps (25) and the done flag is at the group's shape too
    assert td["next", "truncated"][24].item() and td["next", "agents", "done"][24].all()


def test_env_without_adversary_shows_the_true_state_and_checks_policies():
    g = two_player_game(epsilon=0.0)
    env = TabularMGSPAEnv(g, seed=1)
    td = env.rollout(20)
    assert torch.equal(td["agents", "observation"], td["agents", "true_observation"])
    flip = np.zeros((2, 2, 2))
    flip[..., 1] = 1.0
    with pytest.raises(ValueError, match="constraint set"):
        env.set_adversary_policy(flip)
    with pytest.raises(ValueError, match="shape"):
        env.set_adversary_policy(np.ones((2, 2)))
    with pytest.raises(ValueError, match="max_steps"):
        TabularMGSPAEnv(g, max_steps=0)
