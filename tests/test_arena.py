"""Arenas that grow with the teams (density), the sensing range and the local frame (wall distances)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch as th

import envs
from envs.config import density_arena
from sb3_rgr import RGRPPO, layout, recipes


def test_density_sets_the_arena_and_a_limit_that_grows_with_its_side():
    assert density_arena(5, 2, 1.0) == (2.0, 50)
    a, limit = density_arena(50, 20, 1.0)
    assert a == pytest.approx(2 * math.sqrt(70 / 7)) and limit == int(25 * a) == 158
    assert density_arena(50, 20, 1.0, max_cycles=100)[1] == int(50 * a)  # twice the limit at every size
    a4, _ = density_arena(50, 20, 4.0)
    assert a4 == pytest.approx(a / 2)  # four times the density: half the side
    config = envs.make_config("predator-prey", n_agents=20, n_opponents=8, density=1.0)
    assert (config.arena_half_size, config.max_cycles) == density_arena(20, 8, 1.0)
    with pytest.raises(ValueError, match="not both"):
        envs.make_config("predator-prey", density=1.0, arena_half_size=3.0)
    with pytest.raises(ValueError, match="predator-prey option"):
        envs.make_config("defender-attacker", density=1.0)
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match="density must be"):
            envs.make_config("predator-prey", density=bad)
    for name in ("sensing_range", "wall_view"):
        with pytest.raises(ValueError, match=f"{name} must be > 0"):
            envs.make_config("predator-prey", **{name: 0.0})


def _placed(task: envs.NativeVecEnv, agents, prey) -> dict[str, np.ndarray]:
    task.task.agent_pos[0] = agents
    task.task.opp_pos[0] = prey
    return task.observe()


def test_entities_beyond_the_sensing_range_are_masked_out():
    venv = envs.make_vec_env("predator-prey", 1, n_agents=3, n_opponents=2, seed=0, sensing_range=1.0, monitor=False)
    venv.reset()
    obs = _placed(venv, [[0.0, 0.0], [0.5, 0.0], [-1.5, 0.0]], [[0.0, 0.9], [1.2, 1.2]])
    # Agent 0: teammate 1 at 0.5 seen, teammate 2 at 1.5 not; prey 0 at 0.9 seen, prey 1 at 1.7 not.
    assert obs[layout.ALLIES_MASK][0].tolist() == [1.0, 0.0]
    assert obs[layout.OPPONENTS_MASK][0].tolist() == [1.0, 0.0]
    assert np.all(obs[layout.ALLIES][0, 1] == 0) and np.all(obs[layout.OPPONENTS][0, 1] == 0)
    assert obs[layout.ALLIES][0, 0, layout.DIST] == pytest.approx(0.5)
    # Agent 2 sees nobody: both teammates and both prey are beyond 1.0.
    assert obs[layout.ALLIES_MASK][2].tolist() == [0.0, 0.0] and obs[layout.OPPONENTS_MASK][2].tolist() == [0.0, 0.0]
    # The prey's side senses the predators within the same range.
    prey = envs.make_vec_env("predator-prey", 1, n_agents=3, n_opponents=2, seed=0, sensing_range=1.0,
                             learner="prey", monitor=False)
    prey.reset()
    seen = _placed(prey, [[0.0, 0.0], [0.5, 0.0], [-1.5, 0.0]], [[0.0, 0.9], [1.2, 1.2]])
    assert seen[layout.OPPONENTS_MASK][0].tolist() == [1.0, 0.0, 0.0]  # prey 0: predator 0 at 0.9 only
    assert seen[layout.OPPONENTS_MASK][1].tolist() == [0.0, 0.0, 0.0]
    assert seen[layout.ALLIES_MASK][0].tolist() == [0.0]  # the other prey is 1.25 away


def test_out_of_range_teammates_are_out_of_communication():
    from sb3_rgr.modules import neighbour_matrix

    venv = envs.make_vec_env("predator-prey", 1, n_agents=3, n_opponents=1, seed=0, sensing_range=1.0, monitor=False)
    venv.reset()
    obs = _placed(venv, [[0.0, 0.0], [0.5, 0.0], [1.8, 0.0]], [[0.0, 0.5]])
    hears = neighbour_matrix(th.as_tensor(obs[layout.ALLIES_MASK]).reshape(1, 3, 2),
                             th.as_tensor(obs[layout.SELF][:, :2]).reshape(1, 3, 2))
    # 0 and 1 hear each other; 2 is 1.3 from 1 and 1.8 from 0: it hears nobody and nobody hears it.
    assert hears[0, 0, 1] and hears[0, 1, 0] and not hears[0, 2, :2].any() and not hears[0, :2, 2].any()


def test_the_local_frame_adds_clipped_wall_distances():
    venv = envs.make_vec_env("predator-prey", 1, n_agents=2, n_opponents=1, seed=0, wall_view=1.0,
                             arena_half_size=3.0, monitor=False)
    venv.reset()
    obs = _placed(venv, [[2.5, -2.8], [0.0, 0.0]], [[1.0, 1.0]])
    assert venv.observation_space[layout.SELF].shape == (8,)
    assert obs[layout.SELF][0, 4:].tolist() == pytest.approx([1.0, 0.5, 0.2, 1.0])  # west, east, south, north
    assert obs[layout.SELF][1, 4:].tolist() == pytest.approx([1.0, 1.0, 1.0, 1.0])
    assert obs[layout.SELF][0, :2].tolist() == pytest.approx([2.5, -2.8])  # the position stays, for the targets


@pytest.mark.parametrize("method", ["cpf-rgr", "transfer", "mlp"])
def test_a_local_frame_policy_does_not_read_its_world_position(method):
    settings = dataclasses.replace(recipes.tuned("predator-prey"), frame="local", hidden_dim=16, n_envs=4)
    recipe = recipes.get("predator-prey", method, 3, 2, **{f.name: getattr(settings, f.name)
                                                          for f in dataclasses.fields(settings)})
    venv = envs.make_vec_env("predator-prey", **recipe.env_kwargs, seed=0)
    model = RGRPPO(recipe.policy, venv, **recipe.model_kwargs, seed=0, device="cpu")
    obs = venv.reset()
    shifted = {k: v.copy() for k, v in obs.items()}
    shifted[layout.SELF][:, :2] += 7.0  # the same scene anywhere in a bigger world
    with th.no_grad():
        a = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0]).distribution.logits
        b = model.policy.get_distribution(model.policy.obs_to_tensor(shifted)[0]).distribution.logits
        va = model.policy.predict_values(model.policy.obs_to_tensor(obs)[0])
        vb = model.policy.predict_values(model.policy.obs_to_tensor(shifted)[0])
    assert th.equal(a, b) and th.equal(va, vb)
    # ... while the wall columns do count.
    moved = {k: v.copy() for k, v in obs.items()}
    moved[layout.SELF][:, 4:] = 0.1
    with th.no_grad():
        c = model.policy.get_distribution(model.policy.obs_to_tensor(moved)[0]).distribution.logits
    assert not th.equal(a, c)


def test_default_options_keep_the_observation_and_the_policy_kwargs():
    venv = envs.make_vec_env("predator-prey", 2, seed=0, monitor=False)
    assert venv.observation_space[layout.SELF].shape == (4,)
    assert "self_position" not in recipes.policy_kwargs("cpf-rgr", 5, 2)
    assert recipes.env_options(recipes.TUNED) == {}
    local = dataclasses.replace(recipes.TUNED, frame="local", sensing_range=2.0)
    assert recipes.env_options(local) == {"sensing_range": 2.0, "wall_view": recipes.WALL_VIEW}


def test_the_individual_potential_is_flat_beyond_the_sensing_range():
    config = envs.make_config("predator-prey", n_agents=2, n_opponents=1, sensing_range=1.0, reward="individual")
    task = envs.get_task("predator-prey").task_cls(config, 2)
    dist = np.array([[[0.5, 3.0]], [[2.0, 0.2]]])  # (N, M, E): agent 1 of game 0 is beyond the range
    phi = task._potential(dist, np.array([[True], [False]]))
    assert phi.tolist() == [[-5.0, -10.0], [0.0, 0.0]]  # capped at the range; nothing alive: 0
    far = task._potential(np.array([[[5.0]], [[9.0]]]), np.array([[True]]))
    assert far[0, 0] == far[0, 1] == -10.0  # an opponent out of sight neither pays nor costs


@pytest.mark.slow
def test_the_swarm_preset_parses_and_a_tiny_version_trains_and_evaluates(tmp_path, run_main):
    import evaluate
    import train
    from rgr_cli.config import env_options
    from rgr_cli.parsing import parse_train

    args = parse_train(["--preset", "cpu-swarm"]).args
    assert (args.density, args.frame, args.stage_sensing_ranges, args.curriculum) == (
        1.0, "local", "none,2,2", "5v2,20v8+5v2,50v20+5v2")
    assert [env_options(args, s).get("sensing_range") for s in (0, 1, 2, None)] == [None, 2.0, 2.0, 2.0]
    run = tmp_path / "swarm"
    status, err = run_main(train.main, [
        "--preset", "cpu-swarm", "--curriculum", "2v1,4v2+2v1", "--stage-steps", "64,32", "--stage-learning-rates",
        "1e-3,3e-4", "--stage-sensing-ranges", "none,2", "--n-envs", "4", "--n-steps", "8", "--hidden-dim", "16",
        "--n-hops", "1", "--n-minibatches", "2", "--eval-episodes", "4", "--eval-envs", "2", "--no-progress",
        "--run-dir", str(run)])
    assert status == 0, err
    status, err = run_main(evaluate.main, [str(run), "--scenarios", "6v3", "--episodes", "4", "--n-envs", "2",
                                           "--out-dir", str(tmp_path / "eval")])
    assert status == 0, err
    import json

    rows = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert {r["policy"] for r in rows} >= {"CPF-RGR", "Greedy (scripted)"}
    # The run's games: 4v2 at density 1 is a 2.0 * sqrt(6 / 7) arena whose limit grows with it.
    from rgr_cli.runs import resolve_policy

    assert resolve_policy(str(run)).env_options == {"density": 1.0, "sensing_range": 2.0, "wall_view": 2.0}
    # The first stage's file plays its own stage's games: in full view.
    assert resolve_policy(str(run / "stages" / "stage1_2v1.zip")).env_options == {"density": 1.0, "wall_view": 2.0}


@pytest.mark.parametrize("argv, reason", [
    (["--density", "0"], "--density must be > 0, got 0.0"),
    (["--density", "-1"], "--density must be > 0"),
    (["--sensing-range", "0"], "--sensing-range must be > 0, got 0.0"),
    (["--task", "defender-attacker", "--density", "1"], "--density is a predator-prey option"),
])
def test_bad_arena_options_exit_with_one_line(run_main, argv, reason):
    import evaluate
    import train

    for main, extra in ((train.main, []), (evaluate.main, ["--task", "predator-prey"])):
        if main is evaluate.main and "defender-attacker" in argv:
            extra = []
        status, err = run_main(main, [*extra, *argv])
        lines = err.strip().splitlines()
        assert status == 2 and len(lines) == 1 and reason in lines[0], err


def test_the_time_to_capture_curve_ends_at_the_catch_rate():
    from rgr_cli.stats import summarize

    # Two episodes of 2 opponents: removals at steps 3 and 5 in the first, one at step 2 in the second (of 6 steps).
    s = summarize("p", "m", "predator-prey", "2v2", [1.0, 0.5], [5, 6], [True, False], caught=[2, 1],
                  opponents=[2, 2], capture_steps=[8, 2], timeouts=[False, True], capture_times=[3, 5, 2])
    assert s.capture_curve == [0.0, 25.0, 50.0, 50.0, 75.0, 75.0]
    assert s.capture_curve[-1] == s.catch_rate and s.time_to_capture == pytest.approx(10 / 3)


def test_the_catch_rate_interval_is_a_bootstrap_that_stays_inside_the_values():
    from rgr_cli.stats import bootstrap_ci, summarize

    rng = np.random.default_rng(3)
    # 1000 episodes of 40 prey with nearly every prey caught: a t interval would reach past 100 %.
    caught = np.minimum(40, rng.poisson(39.9, size=1000))
    s = summarize("p", "m", "predator-prey", "100v40", np.zeros(1000), np.full(1000, 50), caught == 40,
                  caught=caught, opponents=np.full(1000, 40), capture_steps=caught * 10,
                  timeouts=caught < 40)
    assert s.catch_low < s.catch_rate < s.catch_high <= 100.0
    assert (s.catch_low, s.catch_high) == bootstrap_ci(100 * caught / 40)  # the same episodes, the same interval
    # The percentile bootstrap of a mean of 1000 draws sits close to the normal interval where that one is valid.
    x = rng.normal(10.0, 2.0, size=1000)
    low, high = bootstrap_ci(x)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert low == pytest.approx(x.mean() - half, abs=0.02) and high == pytest.approx(x.mean() + half, abs=0.02)
    assert bootstrap_ci([100.0] * 5) == (100.0, 100.0)
    assert all(np.isnan(v) for v in bootstrap_ci([50.0]))


def test_evaluate_writes_the_time_to_capture_curves(run_main, tmp_path):
    import json

    import evaluate

    status, err = run_main(evaluate.main, ["--task", "predator-prey", "--episodes", "6", "--n-envs", "3",
                                           "--out-dir", str(tmp_path)])
    assert status == 0, err
    rows = json.loads((tmp_path / "results.json").read_text())
    greedy = next(r for r in rows if r["policy"] == "Greedy (scripted)")
    assert greedy["capture_curve"][-1] == pytest.approx(greedy["catch_rate"], abs=1e-3)  # rounded to 3 places
    assert (tmp_path / "time_to_capture.png").stat().st_size > 0
    assert "capture_curve" not in (tmp_path / "results.csv").read_text().splitlines()[0]


@pytest.mark.parametrize("argv, reason", [
    (["--curriculum", "5v2,7v3", "--stage-sensing-ranges", "2"], "gives 1 ranges for 2 stages"),
    (["--curriculum", "5v2,7v3", "--stage-sensing-ranges", "none,0"], "--sensing-range must be > 0, got 0.0"),
    (["--curriculum", "5v2,7v3", "--stage-sensing-ranges", "none,far"], "write numbers or none"),
    (["--sensing-range", "2", "--stage-sensing-ranges", "2"], "not both"),
])
def test_bad_stage_sensing_ranges_exit_with_one_line(run_main, argv, reason):
    import train

    status, err = run_main(train.main, argv)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and reason in lines[0], err
