"""The extractor's building blocks, one at a time: masking, equivariance, finiteness."""

from __future__ import annotations

import pytest
import torch as th

from sb3_rgr import kernels
from sb3_rgr.modules import (
    AgentGraphReasoning,
    OpponentGraphReasoning,
    OpponentLSTM,
    StatePredictor,
    TeamCommunication,
    masked_softmax,
    neighbour_matrix,
    self_as_entity,
)

th.set_num_threads(1)
D = 8


@pytest.fixture(autouse=True)
def _seed():
    th.manual_seed(0)


def opponents_batch(rows: int = 6, m: int = 4):
    opponents = th.randn(rows, m, 4)
    mask = (th.rand(rows, m) < 0.6).float()
    mask[0] = 0.0  # a row with every opponent dead
    mask[1] = 1.0
    return opponents * mask[..., None], mask


def test_masked_softmax_zero_weight_and_all_masked_rows():
    scores = th.randn(3, 5, requires_grad=True)
    mask = th.tensor([[1, 0, 1, 0, 0], [0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=th.float32)
    w = masked_softmax(scores, mask)
    assert th.all(w[mask == 0] == 0)
    assert th.allclose(w[0].sum(), th.tensor(1.0)) and th.allclose(w[2].sum(), th.tensor(1.0))
    assert th.all(w[1] == 0)
    w.sum().backward()
    assert th.isfinite(scores.grad).all()


def test_self_as_entity_zero_position_then_velocity():
    s = th.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    assert th.equal(self_as_entity(s, 4), th.tensor([[0.0, 0.0, 3.0, 4.0]]))
    # distance / direction to itself and the task extras are zero, whatever else the self row holds
    assert th.equal(self_as_entity(s, 7), th.tensor([[0.0, 0.0, 3.0, 4.0, 0.0, 0.0, 0.0]]))
    assert th.equal(self_as_entity(s[:, :2], 4), th.zeros(1, 4))


def test_agent_graph_ignores_dead_opponents_and_their_order():
    module = AgentGraphReasoning(4, 4, D)
    s = th.randn(6, 4)
    opponents, mask = opponents_batch()
    out = module(s, opponents, mask)
    assert out.shape == (6, 2 * D)
    changed = opponents + th.randn_like(opponents) * 10 * (1 - mask[..., None])
    assert th.allclose(module(s, changed, mask), out)
    perm = th.randperm(4)
    assert th.allclose(module(s, opponents[:, perm], mask[:, perm]), out, atol=1e-6)
    # no alive opponent: the attended part is zero, the agent part is h_i
    assert th.all(out[0, :D] == 0)


def test_agent_graph_attention_follows_eq_3_to_5():
    module = AgentGraphReasoning(4, 4, D)
    s, opponents = th.randn(1, 4), th.randn(1, 3, 4)
    mask = th.tensor([[1.0, 1.0, 0.0]])
    h = module.agent_encoder(s)[0]
    h_opp = module.opponent_encoder(opponents)[0, :2]
    a = th.softmax(h_opp @ h / D**0.5, dim=0)
    expected = th.cat([(a[:, None] * h_opp).sum(0), h])
    assert th.allclose(module(s, opponents, mask)[0], expected, atol=1e-6)


def test_agent_graph_distance_prior_starts_at_the_nearest_opponent_and_is_learned():
    s = th.randn(5, 7)
    opponents = th.randn(5, 3, 7)
    opponents[..., 4] = th.tensor([2.0, 0.5, 1.0])  # the distance column: opponent 1 is the nearest
    mask = th.ones(5, 3)
    plain = AgentGraphReasoning(7, 7, D)
    assert plain.distance_weight is None and "distance_weight" not in plain.state_dict()  # saved models unchanged
    module = AgentGraphReasoning(7, 7, D, distance_prior=50.0)
    module.load_state_dict({**plain.state_dict(), "distance_weight": th.tensor(50.0)})
    h_nearest = module.opponent_encoder(opponents[:, 1])
    assert th.allclose(module(s, opponents, mask)[:, :D], h_nearest, atol=1e-5)
    # The scores are the plain module's minus kappa * dist: with kappa = 1 the weights are the plain ones times
    # exp(-dist), renormalised.
    module.distance_weight.data.fill_(1.0)
    h = plain.agent_encoder(s)
    h_opp = plain.opponent_encoder(opponents)
    a = th.softmax((h_opp @ h[..., None])[..., 0] / D**0.5 - opponents[..., 4], dim=1)
    assert th.allclose(module(s, opponents, mask)[:, :D], (a[..., None] * h_opp).sum(1), atol=1e-6)
    module(s, opponents, mask).sum().backward()
    assert module.distance_weight.grad is not None and module.distance_weight.grad != 0
    with pytest.raises(ValueError, match="distance_prior"):
        AgentGraphReasoning(7, 7, D, distance_prior=-1.0)


def test_opponent_graph_equivariant_and_masked():
    module = OpponentGraphReasoning(4, D)
    agents, agents_mask = th.randn(6, 3, 4), th.ones(6, 3)
    agents_mask[2, 1] = 0.0
    opponents, mask = opponents_batch()
    out = module(agents, agents_mask, opponents, mask)
    assert out.shape == (6, 4, D) and th.isfinite(out).all()
    perm = th.randperm(4)
    assert th.allclose(module(agents, agents_mask, opponents[:, perm], mask[:, perm]), out[:, perm], atol=1e-6)
    # the order of the agents (sources) does not matter
    aperm = th.tensor([0, 2, 1])
    assert th.allclose(module(agents[:, aperm], agents_mask[:, aperm], opponents, mask), out, atol=1e-6)
    alive = mask.bool()
    dead_changed = opponents + th.randn_like(opponents) * (1 - mask[..., None])
    assert th.allclose(module(agents, agents_mask, dead_changed, mask)[alive], out[alive], atol=1e-6)
    absent_changed = agents.clone()
    absent_changed[2, 1] += 5.0
    assert th.allclose(module(absent_changed, agents_mask, opponents, mask), out, atol=1e-6)


def test_opponent_graph_relation_weights_are_gat_style():
    module = OpponentGraphReasoning(4, D)
    agents, opponents = th.randn(1, 2, 4), th.randn(1, 2, 4)
    z_src = th.cat([module.agent_encoder(agents), module.opponent_encoder(opponents)], dim=1)[0]
    z_opp = z_src[2:]
    a_t, a_s = module.pair_score.weight
    e = (z_opp @ a_t)[:, None] + (z_src @ a_s)[None, :]
    a = th.softmax(th.nn.functional.leaky_relu(e, 0.2), dim=1)
    expected = th.relu(module.message(a @ z_src))
    assert th.allclose(module(agents, th.ones(1, 2), opponents, th.ones(1, 2))[0], expected, atol=1e-6)


@pytest.mark.parametrize("fused", [True, False])
def test_opponent_graph_residual_keeps_each_opponents_own_state(fused, monkeypatch):
    """With uniform relation weights every opponent's message is the same mean; the residual adds U z_j back,
    equal to the formula, on the fused kernel and the plain path alike, and equivariant as before."""
    if not fused:
        monkeypatch.setattr(kernels, "usable", lambda x: False)
    plain, residual = OpponentGraphReasoning(4, D), OpponentGraphReasoning(4, D, residual=True)
    residual.load_state_dict(plain.state_dict(), strict=False)
    for module in (plain, residual):
        th.nn.init.zeros_(module.pair_score.weight)
    agents, opponents = th.randn(3, 2, 4), th.randn(3, 3, 4)
    ones_a, ones_o = th.ones(3, 2), th.ones(3, 3)
    flat = plain(agents, ones_a, opponents, ones_o)
    assert th.allclose(flat[:, :1].expand_as(flat), flat, atol=1e-6)
    z_src = th.relu(th.cat([plain.agent_encoder[0](agents), plain.opponent_encoder[0](opponents)], dim=1))
    expected = th.relu(plain.message(z_src.mean(dim=1, keepdim=True)) + residual.residual(z_src[:, 2:]))
    out = residual(agents, ones_a, opponents, ones_o)
    assert th.allclose(out, expected, atol=1e-5)
    assert not th.allclose(out[:, :1].expand_as(out), out, atol=1e-3)
    perm = th.tensor([2, 0, 1])
    assert th.allclose(residual(agents, ones_a, opponents[:, perm], ones_o), out[:, perm], atol=1e-5)


def test_state_predictor_starts_at_current_position_and_learns_displacement():
    module = StatePredictor(D)
    h, opponents = th.randn(5, 3, D), th.randn(5, 3, 4)
    assert th.equal(module(h, opponents), opponents[..., :2])
    optimizer = th.optim.Adam(module.parameters(), lr=1e-2)
    for _ in range(50):
        loss = (module(h, opponents) - (opponents[..., :2] + 0.3)).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < 0.01


def test_lstm_equals_running_on_alive_rows_only():
    module = OpponentLSTM(D)
    h = th.randn(6, 4, D)
    _, mask = opponents_batch()
    out = module(h, mask)
    assert out.shape == (6, D)
    assert th.all(out[0] == 0)
    for r in range(6):
        alive = h[r][mask[r].bool()]
        if len(alive) == 0:
            continue
        expected = module.lstm(alive[None])[0][0, -1]
        assert th.allclose(out[r], expected, atol=1e-6)
    changed = h + th.randn_like(h) * (1 - mask[..., None])
    assert th.allclose(module(changed, mask), out, atol=1e-6)


def test_lstm_gradients_finite_with_all_dead():
    module = OpponentLSTM(D)
    h = th.randn(3, 2, D, requires_grad=True)
    module(h, th.zeros(3, 2)).sum().backward()
    assert th.all(h.grad == 0)


def test_neighbour_matrix_matches_the_ally_convention():
    b, n = 2, 4
    allies_mask = (th.rand(b, n, n - 1) < 0.5).float()
    hears = neighbour_matrix(allies_mask)
    for t in range(b):
        for i in range(n):
            for k in range(n):
                expected = True if i == k else bool(allies_mask[t, i, k - (k > i)])
                assert bool(hears[t, i, k]) == expected
    pos = th.tensor([[[0.0, 0.0], [0.5, 0.0], [3.0, 0.0], [0.0, 0.9]]])
    ranged = neighbour_matrix(th.ones(1, n, n - 1), pos, comm_range=1.0)
    assert ranged[0].tolist() == [
        [True, True, False, True],
        [True, True, False, False],
        [False, False, True, False],
        [True, False, False, True],
    ]
    assert neighbour_matrix(th.ones(3, 1, 0)).tolist() == [[[True]]] * 3


@pytest.mark.parametrize("n_heads", [1, 2])
def test_communication_is_permutation_equivariant(n_heads):
    module = TeamCommunication(D, n_heads=n_heads, n_hops=3)
    m = th.randn(4, 5, D)
    neighbours = neighbour_matrix((th.rand(4, 5, 4) < 0.7).float())
    out = module(m, neighbours)
    assert out.shape == (4, 5, D)
    perm = th.randperm(5)
    permuted = module(m[:, perm], neighbours[:, perm][:, :, perm])
    assert th.allclose(permuted, out[:, perm], atol=1e-5)


def test_communication_follows_eq_9_for_one_hop():
    module = TeamCommunication(D, n_heads=1, n_hops=1)
    m = th.randn(1, 3, D)
    wq, wk, wv = module.qkv.weight.chunk(3, dim=0)
    q, k, v = m[0] @ wq.T, m[0] @ wk.T, m[0] @ wv.T
    expected = th.relu(th.softmax(q @ k.T / D**0.5, dim=1) @ v)
    assert th.allclose(module(m, th.ones(1, 3, 3, dtype=th.bool))[0], expected, atol=1e-5)


def test_communication_isolated_agent_hears_only_itself():
    module = TeamCommunication(D, n_hops=3)
    m = th.randn(1, 3, D)
    neighbours = th.tensor([[[True, True, False], [True, True, False], [False, False, True]]])
    out = module(m, neighbours)
    changed = m.clone()
    changed[0, :2] += 1.0
    again = module(changed, neighbours)
    assert th.allclose(again[0, 2], out[0, 2])
    assert not th.allclose(again[0, 0], out[0, 0])
    alone = module(m[:, 2:], th.ones(1, 1, 1, dtype=th.bool))
    assert th.allclose(alone[0, 0], out[0, 2], atol=1e-6)


def test_communication_validates_sizes():
    with pytest.raises(ValueError, match="multiple of n_heads"):
        TeamCommunication(10, n_heads=4)
    with pytest.raises(ValueError, match="n_hops"):
        TeamCommunication(8, n_hops=0)


def test_lstm_large_batches_take_the_native_kernel_with_the_same_result():
    module = OpponentLSTM(D)
    h = th.randn(OpponentLSTM.ONEDNN_MAX_ROWS + 4, 3, D)
    mask = (th.rand(h.shape[0], 3) < 0.7).float()
    big = module(h, mask)
    small = th.cat([module(h[i : i + 2048], mask[i : i + 2048]) for i in range(0, len(h), 2048)])
    assert th.allclose(big, small, atol=1e-5)
    assert th.backends.mkldnn.enabled
