"""RGRExtractor and RGRPolicy on synthetic team observations: shapes on every team size, masking,
equivariance, the team check, size-agnostic weights and the SB3 init / optimizer traps."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_rgr import layout
from sb3_rgr.extractor import RGRExtractor
from sb3_rgr.policies import RGRPolicy

th.set_num_threads(1)
SIZES = [(5, 2), (7, 3), (10, 4), (15, 5), (20, 6), (2, 3), (3, 5), (5, 8), (7, 10), (10, 15), (1, 1)]
SMALL = dict(hidden_dim=8, n_heads=2, n_hops=2)


def team_obs(agent_pos, agent_vel, opp_pos, opp_vel, alive, keys=None) -> dict[str, th.Tensor]:
    """Layout rows (B * N) built from world states, teammates in index order without the agent."""
    b, n, _ = agent_pos.shape
    m = opp_pos.shape[1]
    own = th.cat([agent_pos, agent_vel], dim=-1)
    ally_idx = th.tensor([[j for j in range(n) if j != i] for i in range(n)], dtype=th.long).reshape(n, n - 1)
    allies = own[:, ally_idx].clone()
    allies[..., :2] -= agent_pos[:, :, None]
    opponents = th.cat([opp_pos[:, None] - agent_pos[:, :, None], opp_vel[:, None].expand(b, n, m, 2)], dim=-1)
    opponents = opponents * alive[:, None, :, None]
    if keys is None:
        keys = th.arange(b, dtype=th.float32)
    team = th.stack([keys, th.zeros(b)], dim=-1)
    allies = th.from_numpy(layout.entity_rows(allies[..., :2].numpy(), allies[..., 2:].numpy()))
    opponents = th.from_numpy(layout.entity_rows(opponents[..., :2].numpy(), opponents[..., 2:].numpy()))
    width = layout.ENTITY_DIM
    return {
        layout.SELF: own.reshape(b * n, 4),
        layout.ALLIES: allies.reshape(b * n, n - 1, width),
        layout.ALLIES_MASK: th.ones(b * n, n - 1),
        layout.OPPONENTS: opponents.reshape(b * n, m, width),
        layout.OPPONENTS_MASK: alive.repeat_interleave(n, dim=0),
        layout.TEAM: team.repeat_interleave(n, dim=0),
    }


def random_world(b: int, n: int, m: int, seed: int = 0, p_alive: float = 0.7):
    g = th.Generator().manual_seed(seed)
    alive = (th.rand(b, m, generator=g) < p_alive).float()
    alive[0] = 0.0
    if b > 1:
        alive[1] = 1.0
    return (
        th.rand(b, n, 2, generator=g) * 4 - 2,
        th.randn(b, n, 2, generator=g),
        th.rand(b, m, 2, generator=g) * 4 - 2,
        th.randn(b, m, 2, generator=g),
        alive,
    )


def make_policy(n: int, m: int, **kwargs) -> RGRPolicy:
    return RGRPolicy(layout.make_space(n, m), spaces.Discrete(5), lambda _: 1e-3, **{**SMALL, **kwargs})


@pytest.fixture(autouse=True)
def _seed():
    th.manual_seed(0)


@pytest.mark.parametrize("n,m", SIZES)
@pytest.mark.parametrize("opponent_graph", [True, False])
def test_shapes_on_every_team_size(n, m, opponent_graph):
    extractor = RGRExtractor(layout.make_space(n, m), opponent_graph=opponent_graph, **SMALL)
    obs = team_obs(*random_world(3, n, m))
    features, predictions = extractor.forward_with_predictions(obs)
    assert features.shape == (3 * n, 16) and th.isfinite(features).all()
    if opponent_graph:
        assert predictions.shape == (3 * n, m, 2) and th.isfinite(predictions).all()
    else:
        assert predictions is None
    assert extractor(obs).shape == features.shape


def test_one_set_of_weights_runs_on_any_size():
    extractor = RGRExtractor(layout.make_space(5, 2), **SMALL)
    for n, m in SIZES:
        assert extractor(team_obs(*random_world(2, n, m))).shape == (2 * n, 16)


@pytest.mark.parametrize("opponent_graph", [True, False])
def test_dead_opponents_change_nothing(opponent_graph):
    extractor = RGRExtractor(layout.make_space(4, 5), opponent_graph=opponent_graph, **SMALL)
    obs = team_obs(*random_world(4, 4, 5))
    features, predictions = extractor.forward_with_predictions(obs)
    dead = obs[layout.OPPONENTS_MASK] == 0
    assert dead.any()
    changed = dict(obs)
    noise = th.randn_like(obs[layout.OPPONENTS]) * 3
    changed[layout.OPPONENTS] = th.where(dead[..., None], noise, obs[layout.OPPONENTS])
    features2, predictions2 = extractor.forward_with_predictions(changed)
    assert th.equal(features, features2)
    if opponent_graph:
        assert th.equal(predictions[~dead], predictions2[~dead])


def test_absent_allies_change_nothing_and_are_not_heard():
    extractor = RGRExtractor(layout.make_space(3, 2), **SMALL)
    obs = team_obs(*random_world(2, 3, 2))
    obs[layout.ALLIES_MASK] = obs[layout.ALLIES_MASK].clone()
    obs[layout.ALLIES_MASK][0, 1] = 0.0  # agent 0 of team 0 does not see ally 1 (agent 2)
    base = extractor(obs)
    changed = dict(obs)
    changed[layout.ALLIES] = obs[layout.ALLIES].clone()
    changed[layout.ALLIES][0, 1] += 7.0
    assert th.equal(extractor(changed), base)


def test_all_opponents_dead_is_finite_forward_and_backward():
    policy = make_policy(4, 3)
    pos, vel, opp_pos, opp_vel, _ = random_world(3, 4, 3)
    obs = team_obs(pos, vel, opp_pos, opp_vel, th.zeros(3, 3))
    values, log_prob, entropy, predictions = policy.evaluate_actions_with_predictions(obs, th.zeros(12, dtype=th.long))
    for t in (values, log_prob, entropy, predictions):
        assert th.isfinite(t).all()
    (values.sum() + log_prob.sum() + predictions.sum()).backward()
    assert all(th.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def test_team_permutation_permutes_the_output():
    extractor = RGRExtractor(layout.make_space(5, 3), **SMALL)
    pos, vel, opp_pos, opp_vel, alive = random_world(2, 5, 3)
    features, predictions = extractor.forward_with_predictions(team_obs(pos, vel, opp_pos, opp_vel, alive))
    perm = th.tensor([3, 0, 4, 1, 2])
    f2, p2 = extractor.forward_with_predictions(team_obs(pos[:, perm], vel[:, perm], opp_pos, opp_vel, alive))
    assert th.allclose(f2.view(2, 5, -1), features.view(2, 5, -1)[:, perm], atol=1e-5)
    assert th.allclose(p2.view(2, 5, 3, 2), predictions.view(2, 5, 3, 2)[:, perm], atol=1e-5)


def test_opponent_permutation_invariance_where_promised():
    pos, vel, opp_pos, opp_vel, alive = random_world(2, 3, 4)
    perm = th.tensor([2, 0, 3, 1])
    obs = team_obs(pos, vel, opp_pos, opp_vel, alive)
    permuted = team_obs(pos, vel, opp_pos[:, perm], opp_vel[:, perm], alive[:, perm])
    transfer = RGRExtractor(layout.make_space(3, 4), opponent_graph=False, **SMALL)
    assert th.allclose(transfer(permuted), transfer(obs), atol=1e-5)
    # CPF-RGR: the LSTM reads nearest-first, so the features ignore the slot order too, and every prediction
    # stays with its own opponent (slot j of the output is opponent j of the input: the target's identity)
    rgr = RGRExtractor(layout.make_space(3, 4), **SMALL)
    f, p = rgr.forward_with_predictions(obs)
    f2, p2 = rgr.forward_with_predictions(permuted)
    assert th.allclose(f2, f, atol=1e-5)
    assert th.allclose(p2, p[:, perm], atol=1e-5)


def test_communication_range_cuts_far_teammates():
    space = layout.make_space(3, 1)
    near = RGRExtractor(space, comm_range=1.0, **SMALL)
    pos = th.tensor([[[0.0, 0.0], [0.8, 0.0], [2.5, 0.0]]])
    obs = team_obs(pos, th.randn(1, 3, 2), th.zeros(1, 1, 2), th.randn(1, 1, 2), th.ones(1, 1))
    features = near(obs)
    m, h_c = features[:, :8], features[:, 8:]
    lonely = near.communication(m[2:][None], th.ones(1, 1, 1, dtype=th.bool))[0, 0]
    assert th.allclose(h_c[2], lonely, atol=1e-6)
    pair = near.communication(m[:2][None], th.ones(1, 2, 2, dtype=th.bool))[0]
    assert th.allclose(h_c[:2], pair, atol=1e-6)
    unlimited = RGRExtractor(space, **SMALL)
    unlimited.load_state_dict(near.state_dict())
    assert not th.allclose(unlimited(obs)[2, 8:], lonely, atol=1e-4)


def test_rows_must_be_whole_teams():
    extractor = RGRExtractor(layout.make_space(3, 2), **SMALL)
    obs = team_obs(*random_world(4, 3, 2))
    with pytest.raises(ValueError, match="not a multiple of the team size N=3"):
        extractor({k: v[:10] for k, v in obs.items()})
    shuffled = {k: v[th.tensor([0, 1, 3, 2, 4, 5, 6, 7, 8, 9, 10, 11])] for k, v in obs.items()}
    with pytest.raises(ValueError, match="mixes teams.*RGRPPO"):
        extractor(shuffled)


def test_transfer_has_no_opponent_graph_parameters():
    rgr = RGRExtractor(layout.make_space(3, 2), **SMALL)
    transfer = RGRExtractor(layout.make_space(3, 2), opponent_graph=False, **SMALL)
    names = {name.split(".")[0] for name, _ in transfer.named_parameters()}
    assert names == {"agent_graph", "fusion", "communication"}
    assert {"relation_graph", "predictor", "opponent_lstm"} <= {n.split(".")[0] for n, _ in rgr.named_parameters()}


@pytest.mark.parametrize("opponent_graph", [True, False])
def test_one_state_dict_loads_into_every_team_size(opponent_graph):
    source = make_policy(5, 2, opponent_graph=opponent_graph)
    state = source.state_dict()
    for n, m in [(3, 1), (5, 2), (20, 6)]:
        target = make_policy(n, m, opponent_graph=opponent_graph)
        target.load_state_dict(state)
        obs = team_obs(*random_world(2, n, m))
        actions, values, log_prob = target(obs, deterministic=True)
        assert actions.shape == (2 * n,) and values.shape == (2 * n, 1)
        with th.no_grad():
            assert th.equal(target.extract_features(obs), source.extract_features(obs))


@pytest.mark.parametrize("share", [True, False])
def test_every_parameter_is_in_the_optimizer(share):
    policy = make_policy(3, 2, share_features_extractor=share)
    in_optimizer = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert in_optimizer == {id(p) for p in policy.parameters()}
    names = [name for name, _ in policy.named_parameters()]
    assert any("predictor" in name for name in names) and any("opponent_lstm" in name for name in names)


def test_extractor_keeps_its_own_init_and_heads_keep_sb3_orthogonal_init():
    policy = make_policy(3, 2, hidden_dim=16)
    predictor_out = policy.features_extractor.predictor.net[-1]
    assert th.all(predictor_out.weight == 0) and th.all(predictor_out.bias == 0)
    # PyTorch's default Linear init draws biases from U(-1/sqrt(fan_in), 1/sqrt(fan_in)); SB3 zeroes them.
    fusion = policy.features_extractor.fusion[0]
    assert fusion.bias.abs().sum() > 0
    # SB3's orthogonal init with gain 0.01 on the action head: all singular values equal 0.01
    s = th.linalg.svdvals(policy.action_net.weight)
    assert th.allclose(s, th.full_like(s, 0.01), atol=1e-5)
    no_ortho = make_policy(3, 2, hidden_dim=16, ortho_init=False)
    assert no_ortho.action_net.weight.abs().max() > 0.05


def test_predictions_exposed_and_sb3_signatures_kept():
    policy = make_policy(3, 2)
    obs = team_obs(*random_world(2, 3, 2))
    actions, values, log_prob, predictions = policy.forward_with_predictions(obs, deterministic=True)
    assert predictions.shape == (6, 2, 2)
    assert th.equal(policy.predict_opponents(obs), predictions)
    a2, v2, lp2 = policy(obs, deterministic=True)
    assert th.equal(a2, actions) and th.equal(v2, values) and th.equal(lp2, log_prob)
    v3, lp3, ent = policy.evaluate_actions(obs, actions)
    assert th.allclose(v3, values) and th.allclose(lp3, log_prob) and ent.shape == (6,)
    numpy_obs = {k: v.numpy() for k, v in obs.items()}
    predicted, _ = policy.predict(numpy_obs, deterministic=True)
    assert np.array_equal(predicted, actions.numpy())
    assert make_policy(3, 2, opponent_graph=False).predict_opponents(obs) is None


def test_sizes_are_policy_kwargs_and_recorded():
    policy = make_policy(3, 2, hidden_dim=16, n_heads=4, n_hops=1, comm_range=0.5, opponent_graph=False)
    extractor = policy.features_extractor
    assert extractor.hidden_dim == 16 and extractor.communication.n_heads == 4
    assert extractor.communication.n_hops == 1 and extractor.comm_range == 0.5 and not extractor.opponent_graph
    params = policy._get_constructor_parameters()
    assert params["hidden_dim"] == 16 and params["comm_range"] == 0.5 and params["opponent_graph"] is False
    rebuilt = RGRPolicy(**params)
    rebuilt.load_state_dict(policy.state_dict())
    with pytest.raises(ValueError, match="pass \\['hidden_dim'\\] as RGRPolicy arguments"):
        make_policy(3, 2, features_extractor_kwargs=dict(hidden_dim=4))


def test_distance_prior_is_a_recorded_policy_kwarg_that_survives_sb3_init():
    policy = make_policy(3, 2, hidden_dim=16, distance_prior=2.0)
    weight = policy.features_extractor.agent_graph.distance_weight
    assert weight.item() == 2.0  # SB3's orthogonal init and the extractor's reset leave kappa where it starts
    assert any(p is weight for group in policy.optimizer.param_groups for p in group["params"])
    params = policy._get_constructor_parameters()
    assert params["distance_prior"] == 2.0
    rebuilt = RGRPolicy(**params)
    rebuilt.load_state_dict(policy.state_dict())
    assert "features_extractor.agent_graph.distance_weight" not in make_policy(3, 2, hidden_dim=16).state_dict()


def test_policy_rejects_spaces_outside_the_layout():
    with pytest.raises(ValueError, match="Dict observation space"):
        RGRPolicy(spaces.Box(-1, 1, (4,)), spaces.Discrete(5), lambda _: 1e-3)


def test_mean_opponent_summary_ablation():
    """opponent_summary="mean" replaces the LSTM by a projected mean: no LSTM weights, order-free, zero with no
    opponent alive, dead opponents ignored, recorded in the policy's constructor parameters."""
    space = layout.make_space(3, 4)
    mean = RGRExtractor(space, opponent_summary="mean", **SMALL)
    assert not any(isinstance(m, th.nn.LSTM) for m in mean.modules())
    pos, vel, opp_pos, opp_vel, alive = random_world(3, 3, 4)
    obs = team_obs(pos, vel, opp_pos, opp_vel, alive)
    perm = th.tensor([2, 0, 3, 1])
    permuted = team_obs(pos, vel, opp_pos[:, perm], opp_vel[:, perm], alive[:, perm])
    f, p = mean.forward_with_predictions(obs)
    f2, p2 = mean.forward_with_predictions(permuted)
    assert th.allclose(f2, f, atol=1e-5) and th.allclose(p2, p[:, perm], atol=1e-5)
    h_opp = th.randn(2, 4, SMALL["hidden_dim"])
    mask = th.tensor([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    h_r = mean.opponent_lstm(h_opp, mask)
    expected = th.tanh(mean.opponent_lstm.proj(h_opp[0, [0, 2]].mean(dim=0)))
    assert th.allclose(h_r[0], expected, atol=1e-6) and th.equal(h_r[1], th.zeros_like(h_r[1]))
    policy = make_policy(3, 4, opponent_summary="mean")
    assert policy._get_constructor_parameters()["opponent_summary"] == "mean"
    with pytest.raises(ValueError, match="unknown opponent_summary"):
        RGRExtractor(space, opponent_summary="max", **SMALL)


def test_relation_residual_is_a_recorded_policy_kwarg_and_keeps_the_promises():
    """relation_residual=True adds the residual map to the opponent graph only, is recorded for save/load, and the
    model keeps its invariances: dead opponents change nothing, every team size runs on one state dict."""
    policy = make_policy(3, 2, relation_residual=True)
    extractor = policy.features_extractor
    assert extractor.relation_graph.residual is not None
    assert make_policy(3, 2).features_extractor.relation_graph.residual is None
    params = policy._get_constructor_parameters()
    assert params["relation_residual"] is True
    RGRPolicy(**params).load_state_dict(policy.state_dict())
    for n, m in [(2, 1), (6, 4)]:
        make_policy(n, m, relation_residual=True).load_state_dict(policy.state_dict())
    pos, vel, opp_pos, opp_vel, alive = random_world(4, 3, 2)
    alive[:, 1] = False
    moved = opp_pos.clone()
    moved[:, 1] += 3.0
    with th.no_grad():
        f = policy.extract_features(team_obs(pos, vel, opp_pos, opp_vel, alive))
        g = policy.extract_features(team_obs(pos, vel, moved, opp_vel, alive))
    assert all(th.equal(a, b) for a, b in zip(f, g))
