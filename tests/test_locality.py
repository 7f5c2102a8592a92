"""Locality in RGRExtractor (``nearest_allies`` / ``nearest_opponents``): the fast path equals the full computation
on the entities it keeps (outputs and gradients), changes nothing on scenarios within its limits, hears exactly the
nearest teammates, and leaves the unpredicted opponents out of the prediction loss and the intrinsic reward."""

from __future__ import annotations

import pytest
import torch as th

from sb3_rgr import layout
from sb3_rgr.extractor import RGRExtractor
from sb3_rgr.intrinsic import intrinsic_reward, prediction_loss
from tests.test_extractor import random_world, team_obs

th.set_num_threads(1)
SMALL = dict(hidden_dim=8, n_hops=2, relation_residual=True)


def extractor(n: int, m: int, **kwargs) -> RGRExtractor:
    th.manual_seed(0)
    return RGRExtractor(layout.make_space(n, m), **{**SMALL, **kwargs})


def world(n: int, m: int, b: int = 3, seed: int = 0) -> dict[str, th.Tensor]:
    return team_obs(*random_world(b, n, m, seed=seed))


def nearest_order(rows: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Slots by (dead last, then distance), the reference's own sort."""
    dist = rows[..., 0].hypot(rows[..., 1])
    return th.argsort(th.where(mask > 0, dist, th.inf), dim=1, stable=True)


def loss_of(features: th.Tensor, predictions: th.Tensor | None, mask: th.Tensor) -> th.Tensor:
    loss = features.square().sum()
    if predictions is not None:
        loss = loss + prediction_loss(predictions, th.zeros_like(predictions), mask)
    return loss


def grads(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {name: p.grad.clone() for name, p in module.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("n,m,k", [(1, 1, 1), (5, 2, 1), (7, 3, 2), (20, 6, 3), (20, 6, 2), (3, 5, 2), (10, 15, 3)])
@pytest.mark.parametrize("opponent_graph", [True, False])
def test_nearest_opponents_equals_the_full_model_on_the_kept_opponents(n, m, k, opponent_graph):
    local = extractor(n, m, nearest_opponents=k, opponent_graph=opponent_graph)
    obs = world(n, m)
    order = nearest_order(obs[layout.OPPONENTS], obs[layout.OPPONENTS_MASK])[:, : min(k, m)]
    reduced = dict(obs)
    reduced[layout.OPPONENTS] = th.gather(
        obs[layout.OPPONENTS], 1, order[..., None].expand(-1, -1, obs[layout.OPPONENTS].shape[-1])
    )
    reduced[layout.OPPONENTS_MASK] = th.gather(obs[layout.OPPONENTS_MASK], 1, order)
    full = extractor(n, order.shape[1], opponent_graph=opponent_graph)
    full.load_state_dict(local.state_dict())

    features, predictions = local.forward_with_predictions(obs)
    ref_features, ref_predictions = full.forward_with_predictions(reduced)
    th.testing.assert_close(features, ref_features, atol=1e-5, rtol=1e-5)
    loss_of(features, predictions, obs[layout.OPPONENTS_MASK]).backward()
    loss_of(ref_features, ref_predictions, reduced[layout.OPPONENTS_MASK]).backward()
    got, want = grads(local), grads(full)
    assert got.keys() == want.keys()
    for name in want:
        th.testing.assert_close(got[name], want[name], atol=1e-5, rtol=1e-4, msg=name)
    if not opponent_graph:
        assert predictions is None
        return
    kept = th.gather(predictions, 1, order[..., None].expand(-1, -1, 2))
    th.testing.assert_close(kept, ref_predictions, atol=1e-5, rtol=1e-5)
    predicted = ~predictions[..., 0].isnan()
    assert int(predicted.sum()) == order.numel()  # exactly the kept slots; the rest are NaN


@pytest.mark.parametrize("n,m", [(5, 2), (2, 3), (1, 1), (4, 3)])
def test_locality_within_its_limits_is_the_full_model_exactly(n, m):
    local = extractor(n, m, nearest_allies=4, nearest_opponents=3)
    full = extractor(n, m)
    obs = world(n, m)
    f, p = local.forward_with_predictions(obs)
    f2, p2 = full.forward_with_predictions(obs)
    assert th.equal(f, f2) and th.equal(p, p2)


@pytest.mark.parametrize("n,k", [(6, 1), (10, 4), (20, 4), (20, 0)])
def test_nearest_allies_relate_to_and_hear_exactly_the_nearest_teammates(n, k):
    local = extractor(n, 3, nearest_allies=k)
    obs = world(n, 3, b=2)
    # One absent teammate per team: never chosen while present ones remain, never heard.
    obs[layout.ALLIES_MASK][:, -1] = 0.0
    seen = {}
    local.relation_graph.register_forward_hook(lambda mod, args, out: seen.update(agents=args[0], mask=args[1]))
    local.communication.register_forward_hook(lambda mod, args, out: seen.update(neighbours=args[1]))
    local.forward_with_predictions(obs)

    allies, allies_mask = obs[layout.ALLIES], obs[layout.ALLIES_MASK]
    order = nearest_order(allies, allies_mask)[:, :k]
    want_rows = th.gather(allies * allies_mask[..., None], 1, order[..., None].expand(-1, -1, allies.shape[-1]))
    th.testing.assert_close(seen["agents"][:, 1:], want_rows)
    assert th.equal(seen["mask"][:, 1:], th.gather(allies_mask, 1, order))

    rows = allies.shape[0]
    heard = th.zeros(rows, n, dtype=th.bool)
    agent = th.arange(rows) % n
    for c in range(k):
        teammate = order[:, c] + (order[:, c] >= agent).long()  # ally column -> agent index
        heard[th.arange(rows), teammate] = th.gather(allies_mask, 1, order[:, c : c + 1]).squeeze(1) > 0
    heard[th.arange(rows), agent] = True
    assert th.equal(seen["neighbours"].reshape(rows, n), heard)


def test_removed_opponents_leave_the_selection():
    """An opponent that dies is replaced by the next nearest alive one at the next call (nothing is cached)."""
    local = extractor(5, 6, nearest_opponents=2)
    obs = world(5, 6, b=2)
    obs[layout.OPPONENTS_MASK][:] = 1.0
    _, before = local.forward_with_predictions(obs)
    nearest = nearest_order(obs[layout.OPPONENTS], obs[layout.OPPONENTS_MASK])[:, 0]
    killed = {k: v.clone() for k, v in obs.items()}
    killed[layout.OPPONENTS_MASK][th.arange(10), nearest] = 0.0
    killed[layout.OPPONENTS][th.arange(10), nearest] = 0.0
    _, after = local.forward_with_predictions(killed)
    assert bool(before[th.arange(10), nearest, 0].isfinite().all())
    assert bool(after[th.arange(10), nearest, 0].isnan().all())
    assert int((~after[..., 0].isnan()).sum()) == 20


def test_unpredicted_slots_are_left_out_of_the_loss_and_the_reward():
    predictions = th.tensor([[[1.0, 0.0], [float("nan"), float("nan")]], [[0.0, 2.0], [3.0, 0.0]]], requires_grad=True)
    targets = th.zeros(2, 2, 2)
    mask = th.ones(2, 2)
    th.testing.assert_close(intrinsic_reward(predictions, targets, mask), th.tensor([1.0, 6.5]))
    loss = prediction_loss(predictions, targets, mask)
    th.testing.assert_close(loss, th.tensor(14.0 / 3))
    loss.backward()
    assert bool(predictions.grad.isfinite().all()) and float(predictions.grad[0, 1].abs().sum()) == 0.0


def test_rgrppo_trains_with_unpredicted_slots_and_logs_finite_losses():
    """A 6v4 team keeping its nearest 2 opponents: the rollout's intrinsic reward and the update's prediction loss
    see NaN slots and stay finite; the saved model keeps its locality."""
    from envs import make_vec_env
    from sb3_rgr import RGRPPO

    env = make_vec_env("predator-prey", 2, n_agents=6, n_opponents=4, seed=0)
    model = RGRPPO("RGRPolicy", env, n_steps=8, batch_size=24, n_epochs=1, seed=0, device="cpu",
                   policy_kwargs=dict(hidden_dim=8, nearest_allies=2, nearest_opponents=2))
    model.learn(2 * 8 * env.num_envs)
    logged = model.logger.name_to_value
    for key in ("train/pred_loss", "train/loss"):
        assert key in logged and th.isfinite(th.tensor(logged[key])), key
    assert bool(th.isfinite(th.as_tensor(model.rollout_buffer.rewards)).all())  # the intrinsic term included
    assert all(bool(p.isfinite().all()) for p in model.policy.parameters())
    assert model.policy.extractor_sizes["nearest_opponents"] == 2
