"""The attention agent's folded one-block path computes the token path's function, values and gradients."""

from __future__ import annotations

import copy

import pytest
import torch as th

from sb3_qmix.envs.entities import chunk_layout, find_entity_layout
from sb3_qmix.qmix.agents import AttnAgent


class _Spread:
    metadata = {"name": "simple_spread_v3"}


LAYOUTS = [
    ("simple_spread N=3", 18, 3, find_entity_layout(_Spread(), 18, 3)),
    ("simple_spread N=5", 34, 5, find_entity_layout(_Spread(), 34, 5)),
    ("padded chunks", 10, 2, None),  # chunk_layout(10) pads the last chunk to 12 features
    ("layout shorter than obs", 10, 2, (("a", 2, 3), ("chunk", 1, 2))),  # features 8, 9 are read by no entity
    ("one entity", 4, 1, (("self", 1, 4),)),
]


def _perturbed(net: AttnAgent) -> AttnAgent:
    # Non-zero biases everywhere (a fresh LayerNorm has none), so every folded term is exercised.
    with th.no_grad():
        for p in net.parameters():
            p.add_(0.3 * th.randn_like(p))
    return net


@pytest.mark.parametrize(("name", "obs_dim", "n_agents", "layout"), LAYOUTS, ids=[row[0] for row in LAYOUTS])
def test_folded_path_matches_token_path(name, obs_dim, n_agents, layout):
    th.manual_seed(0)
    net = _perturbed(AttnAgent(obs_dim, n_agents, 5, layout))
    assert net.fold
    obs = th.randn(16, n_agents, obs_dim)
    folded, _ = net.features(obs)
    tokens = net._token_features(obs)
    assert folded.shape == tokens.shape == (16, n_agents, 64)
    th.testing.assert_close(folded, tokens, rtol=1e-4, atol=1e-5)
    params = list(net.parameters())
    grads_fold = th.autograd.grad(folded.square().sum(), params, allow_unused=True)
    grads_tok = th.autograd.grad(tokens.square().sum(), params, allow_unused=True)
    for p, g_fold, g_tok in zip(params, grads_fold, grads_tok, strict=True):
        g_fold = th.zeros_like(p) if g_fold is None else g_fold
        g_tok = th.zeros_like(p) if g_tok is None else g_tok
        th.testing.assert_close(g_fold, g_tok, rtol=1e-3, atol=1e-4 * (1 + g_tok.abs().max().item()))


def test_folded_rows_stay_independent():
    # Row b's features depend on row b's observation only (no mixing across batch rows or agents' inputs).
    th.manual_seed(0)
    net = AttnAgent(18, 3, 5, find_entity_layout(_Spread(), 18, 3))
    obs = th.randn(6, 3, 18)
    base, _ = net.features(obs)
    changed = obs.clone()
    changed[2, 1] += 1.0
    out, _ = net.features(changed)
    moved = (out - base).abs().amax(-1) > 0
    assert moved[2, 1] and moved.sum() == 1


def test_two_layers_use_the_token_path():
    net = AttnAgent(18, 3, 5, find_entity_layout(_Spread(), 18, 3), n_layers=2)
    assert not net.fold
    obs = th.randn(4, 3, 18)
    th.testing.assert_close(net.features(obs)[0], net._token_features(obs))


def test_folded_weights_follow_every_parameter_update():
    # Writes to a parameter's .data (SB3's polyak_update of the target network) bump no version
    # counter; a cache keyed on those counters kept the target's initial weights (seen as the
    # two-step game's AttnPolicy runs settling on 7 instead of 8).
    from stable_baselines3.common.utils import polyak_update

    th.manual_seed(0)
    net = AttnAgent(10, 2, 5, chunk_layout(10))
    other = _perturbed(copy.deepcopy(net))
    obs = th.randn(8, 2, 10)
    expected = other._token_features(obs) @ other.q_layer.weight.T + other.q_layer.bias
    with th.no_grad():
        net(obs)
        polyak_update(other.parameters(), net.parameters(), 1.0)
        th.testing.assert_close(net(obs)[0], expected)
        net.load_state_dict(_perturbed(copy.deepcopy(net)).state_dict())
        th.testing.assert_close(net(obs)[0], net.q_layer(net._token_features(obs)))
    optimizer = th.optim.SGD(net.parameters(), lr=0.1)
    net(obs)[0].sum().backward()
    optimizer.step()
    with th.no_grad():
        th.testing.assert_close(net(obs)[0], net.q_layer(net._token_features(obs)), rtol=1e-4, atol=1e-5)
