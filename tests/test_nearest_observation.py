"""The observation of the nearest entities (``observed_allies`` / ``observed_opponents``, ``--observe nearest``): its
rows are the full observation's rows of the entities it names, nearest first; the prediction targets pair the same
opponent across steps by identity; the space declares the team size; and every method computes from it exactly what
it computes from the full observation with the same locality."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from pettingzoo.test import parallel_api_test

import envs
from envs import predator_prey_v0
from sb3_rgr import RGRPPO, layout, recipes
from sb3_rgr.extractor import heard_from_identities
from sb3_rgr.frozen import FrozenPolicy

th.set_num_threads(1)

# A sensing range small enough that some entities drop out, and more entities than each table keeps.
CASES = {
    "predator-prey": (dict(n_agents=8, n_opponents=3, sensing_range=1.5), 4, 2),
    "defender-attacker": (dict(n_agents=4, n_opponents=6, sensing_range=1.0), 1, 3),
}


def pair(task: str, n_envs: int = 3):
    """The full and the nearest-entity VecEnv of one task case, seeded alike."""
    options, k_a, k_o = CASES[task]
    full = envs.make_vec_env(task, n_envs, seed=0, **options)
    near = envs.make_vec_env(task, n_envs, seed=0, observed_allies=k_a, observed_opponents=k_o, **options)
    return full, near


def played(task: str, steps: int = 30):
    """Observations of both envs along the same random moves, step by step."""
    full, near = pair(task)
    a, b = full.reset(), near.reset()
    rng = np.random.default_rng(1)
    out = [(a, b)]
    for _ in range(steps):
        moves = rng.integers(5, size=full.num_envs)
        a, *_ = full.step(moves)
        b, *_ = near.step(moves)
        out.append((a, b))
    return full, near, out


@pytest.mark.parametrize("task", sorted(CASES))
def test_the_space_declares_the_team_and_holds_the_nearest_rows(task):
    options, k_a, k_o = CASES[task]
    _, near = pair(task)
    space = near.observation_space
    assert layout.check_space(space) == (options["n_agents"], options["n_opponents"])
    assert layout.table_rows(space) == (k_a, k_o) and layout.has_identities(space)
    assert space[layout.ALLIES_ID].high.max() == options["n_agents"] - 1
    assert space[layout.OPPONENTS_ID].high.max() == options["n_opponents"] - 1
    assert not layout.has_identities(pair(task)[0].observation_space)


@pytest.mark.parametrize("task", sorted(CASES))
def test_rows_are_the_full_rows_of_the_entities_they_name_nearest_first(task):
    options, k_a, k_o = CASES[task]
    n = options["n_agents"]
    _, near, steps = played(task)
    seen_absent = seen_dead = False
    for a, b in steps:
        assert set(b) == set(near.observation_space.spaces)
        for r in range(a[layout.SELF].shape[0]):
            i = r % n
            np.testing.assert_array_equal(b[layout.SELF][r], a[layout.SELF][r])
            for key, mask_key, id_key, k in ((layout.ALLIES, layout.ALLIES_MASK, layout.ALLIES_ID, k_a),
                                             (layout.OPPONENTS, layout.OPPONENTS_MASK, layout.OPPONENTS_ID, k_o)):
                ids = b[id_key][r].astype(int)
                present = b[mask_key][r] > 0
                assert np.array_equal(ids >= 0, present)
                # Full-table columns of the named entities (the allies table leaves the agent itself out).
                columns = ids - (ids > i) if key == layout.ALLIES else ids
                np.testing.assert_array_equal(b[key][r][present], a[key][r][columns[present]])
                assert not b[key][r][~present].any()
                # Every entity the full observation shows is named, up to the table's length, nearest first.
                assert present.sum() == min(k, int(a[mask_key][r].sum()))
                dist = b[key][r][present, layout.DIST]
                assert np.all(np.diff(dist) >= 0)
                if present.sum() < a[mask_key][r].sum():  # the ones left out are no nearer than the last kept
                    kept = set(columns[present].tolist())
                    left = [c for c in np.flatnonzero(a[mask_key][r]) if c not in kept]
                    assert a[key][r][left, layout.DIST].min() >= dist.max()
                seen_absent |= not present.all()
            seen_dead |= a[layout.OPPONENTS_MASK][r].sum() < options["n_opponents"]
    assert seen_absent and (seen_dead or task == "defender-attacker")


@pytest.mark.parametrize("task", sorted(CASES))
def test_prediction_targets_follow_the_opponent_across_rows(task):
    _, _, steps = played(task)
    for (a, b), (a2, b2) in zip(steps, steps[1:]):
        full, full_mask = layout.prediction_targets(a, a2)
        near, near_mask = layout.prediction_targets(b, b2)
        ids = b[layout.OPPONENTS_ID].astype(int)
        rows = np.arange(ids.shape[0])[:, None]
        expected_mask = np.where(ids >= 0, full_mask[rows, ids.clip(0)], 0.0)
        # The opponent must also be in the row's table at t + 1 (its nearest ones).
        still_seen = (ids[:, :, None] == b2[layout.OPPONENTS_ID][:, None, :]).any(-1)
        np.testing.assert_array_equal(near_mask, expected_mask * still_seen)
        kept = near_mask > 0
        np.testing.assert_allclose(near[kept], full[rows, ids.clip(0)][kept], atol=1e-6)
        as_torch = [{k: th.as_tensor(v) for k, v in o.items()} for o in (b, b2)]
        targets, mask = layout.prediction_targets(*as_torch)
        np.testing.assert_allclose(targets.numpy(), near, atol=1e-6)
        np.testing.assert_array_equal(mask.numpy(), near_mask)


def test_an_opponent_that_moves_to_another_row_keeps_its_target():
    obs = {layout.SELF: np.zeros((1, 4), np.float32),
           layout.OPPONENTS: np.array([[[1, 0, 0, 0], [2, 0, 0, 0]]], np.float32),
           layout.OPPONENTS_MASK: np.ones((1, 2), np.float32), layout.OPPONENTS_ID: np.array([[3, 5]], np.float32)}
    after = {layout.SELF: np.array([[0.5, 0, 0, 0]], np.float32),
             layout.OPPONENTS: np.array([[[1.0, 0, 0, 0], [7, 0, 0, 0]]], np.float32),
             layout.OPPONENTS_MASK: np.array([[1, 1]], np.float32),
             layout.OPPONENTS_ID: np.array([[5, 4]], np.float32)}
    targets, mask = layout.prediction_targets(obs, after)
    # Opponent 5 went from row 1 to row 0; opponent 3 is no longer seen.
    np.testing.assert_array_equal(mask, [[0.0, 1.0]])
    np.testing.assert_allclose(targets[0, 1], [1.5, 0.0])


POLICIES = {
    "cpf-rgr": ("RGRPolicy", lambda k_a, k_o: dict(nearest_allies=k_a, nearest_opponents=k_o)),
    "transfer": ("RGRPolicy", lambda k_a, k_o: dict(nearest_allies=k_a, nearest_opponents=k_o, opponent_graph=False)),
    "mlp": ("EntityMLPPolicy", lambda k_a, k_o: dict(ally_slots=k_a, opponent_slots=k_o)),
}


@pytest.mark.parametrize("task", sorted(CASES))
@pytest.mark.parametrize("method", sorted(POLICIES))
def test_a_policy_computes_the_same_from_either_observation(task, method, tmp_path):
    _, k_a, k_o = CASES[task]
    full, near = pair(task)
    policy, kwargs = POLICIES[method]
    batch = 4 * full.num_envs
    model = RGRPPO(policy, full, policy_kwargs=kwargs(k_a, k_o), n_steps=4, batch_size=batch, seed=0, device="cpu")
    model.save(tmp_path / "m.zip")
    moved = RGRPPO.load_for_env(tmp_path / "m.zip", near, n_steps=4, batch_size=batch, device="cpu")
    a, b = full.reset(), near.reset()
    for _ in range(20):
        with th.no_grad():
            logits = [m.policy.get_distribution(m.policy.obs_to_tensor(o)[0]).distribution.logits
                      for m, o in ((model, a), (moved, b))]
        th.testing.assert_close(logits[0], logits[1], rtol=0, atol=1e-6)
        actions = logits[0].argmax(-1).numpy()
        a, *_ = full.step(actions)
        b, *_ = near.step(actions)


def test_a_policy_built_for_one_team_refuses_a_bigger_one():
    small = envs.make_vec_env("predator-prey", 2, n_agents=8, n_opponents=3, observed_allies=4, observed_opponents=2)
    big = envs.make_vec_env("predator-prey", 2, n_agents=16, n_opponents=3, observed_allies=4, observed_opponents=2)
    model = RGRPPO("RGRPolicy", small, policy_kwargs=dict(nearest_allies=4, nearest_opponents=2), n_steps=4,
                   batch_size=16, device="cpu")
    # The same table shapes: only the identities tell the teams apart.
    with pytest.raises(ValueError, match="beyond the team of N=8"):
        model.predict(big.reset(), deterministic=True)


def test_rgr_ppo_trains_on_the_nearest_observation():
    _, near = pair("predator-prey", n_envs=2)
    model = RGRPPO("RGRPolicy", near, policy_kwargs=dict(hidden_dim=8, nearest_allies=4, nearest_opponents=2),
                   n_steps=8, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(2 * 8 * near.num_envs)
    assert model.rollout_buffer.pred_targets.shape[2] == 2
    assert model.rollout_buffer.pred_mask.any()


def test_heard_teammates_land_in_their_ally_columns():
    # Team of 4, agent 2 (row 2) sees teammates 3 and 0; row 0 sees teammate 1 and an absent row.
    ids = th.tensor([[1.0, -1.0], [0.0, 2.0], [3.0, 0.0], [2.0, 1.0]])
    mask = th.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    heard = heard_from_identities(ids, mask, 4)
    # Agent i's column c is teammate c + (c >= i).
    expected = th.tensor([[1.0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 0, 1]])
    assert th.equal(heard, expected)


def test_the_layout_validates_identity_spaces():
    with pytest.raises(ValueError, match="both ally_rows and opponent_rows"):
        layout.make_space(5, 2, ally_rows=4)
    with pytest.raises(ValueError, match="ally_rows"):
        layout.make_space(5, 2, ally_rows=5, opponent_rows=2)
    with pytest.raises(ValueError, match="ally_rows"):
        layout.make_space(5, 2, ally_rows=2, opponent_rows=3)
    space = layout.make_space(5, 2, ally_rows=2, opponent_rows=1)
    del space.spaces[layout.OPPONENTS_ID]
    with pytest.raises(ValueError, match="needs both"):
        layout.check_space(space)
    assert layout.check_space(layout.make_space(1, 3, ally_rows=0, opponent_rows=2)) == (1, 3)


def test_options_that_do_not_apply_are_refused():
    with pytest.raises(ValueError, match="observed_allies must be > 0"):
        envs.make_vec_env("predator-prey", 2, observed_allies=0)
    with pytest.raises(ValueError, match="team's observation"):
        envs.make_vec_env("predator-prey", 2, learner="prey", observed_opponents=2)
    with pytest.raises(ValueError, match="every entity"):
        envs.two_teams_env("predator-prey", observed_allies=2)
    with pytest.raises(ValueError, match="nearest_allies >= 1"):
        recipes.Settings(observe="nearest", nearest_allies=None, nearest_opponents=None)
    _, near = pair("predator-prey")
    frozen = FrozenPolicy.__new__(FrozenPolicy)
    with pytest.raises(ValueError, match="every entity"):
        frozen(near.reset())


def test_settings_send_the_locality_to_the_env():
    settings = recipes.Settings(observe="nearest", nearest_allies=4, nearest_opponents=2)
    assert recipes.env_options(settings) == dict(observed_allies=4, observed_opponents=2)
    assert "observed_allies" not in recipes.env_options(recipes.TUNED)


def test_the_pettingzoo_env_observes_the_nearest_too():
    env = predator_prey_v0.parallel_env(n_agents=6, n_opponents=3, observed_allies=2, observed_opponents=2)
    parallel_api_test(env, num_cycles=30)
    obs, _ = env.reset(seed=0)
    assert obs["predator_0"][layout.ALLIES].shape == (2, layout.ENTITY_DIM)
    assert obs["predator_0"][layout.OPPONENTS_ID].shape == (2,)


def test_an_onnx_graph_plays_whole_tables():
    from rgr_cli.model import graph_env_options
    from sb3_rgr.onnx_player import OnnxPolicy

    options = dict(observed_allies=4, observed_opponents=2, sensing_range=2.0, wall_view=2.0)
    assert graph_env_options(options) == dict(sensing_range=2.0, wall_view=2.0)
    _, near = pair("predator-prey")
    with pytest.raises(ValueError, match="whole tables"):
        OnnxPolicy.__new__(OnnxPolicy)(near.reset())


@pytest.mark.slow
def test_train_and_evaluate_a_run_that_observes_the_nearest(tmp_path, monkeypatch):
    import json
    import shutil

    import evaluate
    import train

    monkeypatch.setenv("WANDB_MODE", "disabled")
    run = tmp_path / "run"
    assert train.main(["--observe", "nearest", "--agents", "8", "--opponents", "3", "--total-timesteps", "2048",
                       "--n-envs", "16", "--n-steps", "64", "--workers", "1", "--eval-episodes", "2",
                       "--run-dir", str(run), "--no-progress", "--torch-threads", "1"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["args"]["observe"] == "nearest"
    bare = tmp_path / "policy.zip"  # a file without its run folder: its space names the tables' lengths
    shutil.copy(run / "model.zip", bare)
    model = RGRPPO.load(bare, device="cpu")
    assert layout.table_rows(model.observation_space) == (4, 2)
    out = tmp_path / "eval"
    assert evaluate.main([str(bare), "--scenarios", "20v6", "--episodes", "2", "--torch-threads", "1",
                          "--out-dir", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())
    assert rows[0]["scenario"] == "20v6" and rows[0]["episodes"] == 2
    # Its ONNX graph plays whole tables, as the same weights do through torch.
    from sb3_rgr.onnx_player import OnnxPolicy

    graph = tmp_path / "policy.onnx"
    assert evaluate.main([str(bare), "--episodes", "0", "--export-onnx", str(graph)]) == 0
    full = envs.make_vec_env("predator-prey", 4, n_agents=20, n_opponents=6, seed=3)
    obs = full.reset()
    torch_actions, _ = RGRPPO.load_for_env(bare, full, n_steps=1, batch_size=80, device="cpu").predict(
        obs, deterministic=True)
    np.testing.assert_array_equal(OnnxPolicy(graph)(obs), torch_actions)
