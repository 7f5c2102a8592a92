"""Either side as the learner of an SB3 VecEnv: the opponents' rows and rewards, the other side played inside the env
(scripted or a frozen saved policy), removed opponents' rows left out of RGRPPO's losses, and bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th

import envs
from envs.tasks import get_task, side_of_env_name, task_of_env_name
from sb3_rgr import RGRPPO, FrozenPolicy, layout
from sb3_rgr.rgr_ppo.rgr_ppo import normalized, row_mean, row_mse

TASKS = ("predator-prey", "defender-attacker")
TINY = dict(hidden_dim=8, n_hops=1)


def moves_from(table: np.ndarray):
    """A side policy that plays ``table[t]`` at its ``t``-th call, whatever it observes."""
    calls = iter(table)
    return lambda obs: next(calls)


@pytest.mark.parametrize("task", TASKS)
def test_the_opponents_side_is_the_team_sides_game_from_the_other_side(task):
    """The same game played from both sides with the same moves: the opponents' rows are observe_opponents, their
    reward the opposite of the team reward (the team mode), and both envs end the same episodes."""
    spec = get_task(task)
    n, m, E, T = 3, 2, 3, 60
    rng = np.random.default_rng(0)
    team_moves, opp_moves = rng.integers(5, size=(T, E * n)), rng.integers(5, size=(T, E * m))
    team = envs.make_vec_env(task, E, n, m, seed=4, reward="team", opponent_policy=moves_from(opp_moves))
    opps = envs.make_vec_env(task, E, n, m, seed=4, reward="team", learner=spec.sides[1],
                             opponent_policy=moves_from(team_moves))
    assert opps.num_envs == E * m and layout.check_space(opps.observation_space) == (m, n)
    assert opps.unwrapped.metadata["name"] == spec.side_env_name(spec.sides[1])
    team.reset()
    obs = opps.reset()
    for t in range(T):
        expected = opps.unwrapped.task.observe_opponents()
        assert all(np.array_equal(obs[k], expected[k]) for k in obs)
        _, team_r, team_done, _ = team.step(team_moves[t])
        before = opps.unwrapped.task.alive.reshape(-1).copy()
        obs, opp_r, opp_done, infos = opps.step(opp_moves[t])
        assert np.array_equal(team_done[::n], opp_done[::m])
        # Zero-sum for every opponent in play at the step (a removed one gets 0).
        assert np.allclose(opp_r, np.where(before, -np.repeat(team_r[::n], m), 0.0), atol=1e-6)
        assert all("in_play" in i for i in infos)


def test_the_prey_win_a_time_out_and_the_attackers_only_a_breach():
    prey = envs.make_vec_env("predator-prey", 1, 5, 2, max_cycles=3, learner="prey", monitor=False)
    prey.reset()
    prey.unwrapped.task.agent_pos[0] = [[-1.5, -1.5], [-1.5, 1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 0.0]]
    prey.unwrapped.task.opp_pos[0] = [[0.0, 0.3], [0.3, 0.0]]
    prey.unwrapped.opponent_policy = lambda obs: np.zeros(5, dtype=np.int64)  # the predators stand still
    for _ in range(3):
        _, _, done, infos = prey.step(np.zeros(2, dtype=np.int64))
    assert done.all() and all(i["is_success"] and i["TimeLimit.truncated"] for i in infos)

    attackers = envs.make_vec_env("defender-attacker", 1, 2, 3, max_cycles=3, learner="attackers", monitor=False)
    attackers.reset()
    task = attackers.unwrapped.task
    attackers.unwrapped.opponent_policy = lambda obs: np.zeros(2, dtype=np.int64)
    task.agent_pos[0] = [[-1.8, -1.8], [-1.8, 1.8]]
    task.opp_pos[0] = [[1.5, 0.0], [0.0, 1.5], [-1.5, 0.0]]
    for _ in range(3):
        _, _, done, infos = attackers.step(np.zeros(3, dtype=np.int64))
    assert done.all() and not any(i["is_success"] for i in infos)  # a time-out is a draw
    attackers.reset()
    task.agent_pos[0] = [[-1.8, -1.8], [-1.8, 1.8]]
    task.opp_pos[0] = [[0.31, 0.0], [0.0, 1.5], [-1.5, 0.0]]
    task.opp_vel[0] = 0.0
    _, _, done, infos = attackers.step(np.array([1, 0, 0]))  # attacker 0 steps onto the base (move 1: -x)
    assert done.all() and all(i["is_success"] for i in infos)


def test_a_removed_opponent_is_out_of_play_with_zero_rows_until_its_game_resets():
    venv = envs.make_vec_env("predator-prey", 2, 3, 2, max_cycles=5, learner="prey", monitor=False)
    venv.reset()
    task = venv.unwrapped.task
    venv.unwrapped.opponent_policy = lambda obs: np.zeros(6, dtype=np.int64)
    task.agent_pos[0] = [[0.0, 0.0], [-1.5, -1.5], [1.5, 1.5]]
    task.opp_pos[0] = [[0.05, 0.0], [-1.0, 1.5]]  # prey 0 of game 0 is touching predator 0
    obs, reward, done, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert [i["in_play"] for i in infos] == [False, True, True, True]
    assert reward[0] < 0 and not done.any()  # the capture's cost reaches the prey that was caught
    for k in (layout.SELF, layout.OPPONENTS, layout.OPPONENTS_MASK):
        assert not obs[k][0].any()
    assert obs[layout.ALLIES_MASK][1].tolist() == [0.0]  # its fellow prey no longer sees it
    obs, reward, done, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert reward[0] == 0.0 and not infos[0]["in_play"]
    for _ in range(3):
        obs, reward, done, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert done.all() and all(i["in_play"] for i in infos)  # reset: every prey back in play
    # Its own episode ended at the capture: no time-out bootstrap for it.
    assert [i["TimeLimit.truncated"] for i in infos] == [False, True, True, True]


def test_rows_out_of_play_are_left_out_of_every_loss():
    """The masked losses on a batch equal the plain losses on the rows in play alone."""
    gen = th.Generator().manual_seed(0)
    values, target = th.randn(12, generator=gen), th.randn(12, generator=gen)
    active = th.tensor([1, 0, 1, 1, 0, 0, 1, 1, 1, 0, 1, 1], dtype=th.float32)
    keep = active.bool()
    assert th.allclose(row_mean(values, active), values[keep].mean())
    assert th.allclose(row_mse(target, values, active), th.nn.functional.mse_loss(target[keep], values[keep]))
    norm = normalized(values, active)
    kept = values[keep]
    assert th.allclose(norm[keep], (kept - kept.mean()) / (kept.std(unbiased=False) + 1e-8), atol=1e-6)
    assert not norm[~keep].any()
    # Without a mask, the plain operations PPO uses.
    assert th.equal(row_mean(values, None), values.mean())
    assert th.equal(row_mse(target, values, None), th.nn.functional.mse_loss(target, values))


def test_rgrppo_stores_which_rows_were_in_play_and_cuts_their_returns():
    venv = envs.make_vec_env("predator-prey", 4, 3, 2, max_cycles=10, learner="prey", seed=1)
    model = RGRPPO("RGRPolicy", venv, n_steps=10, batch_size=8, n_epochs=1, seed=0, device="cpu", policy_kwargs=TINY)
    model.learn(10 * venv.num_envs)
    buffer = model.rollout_buffer
    active = buffer.active.reshape(10, venv.num_envs)
    starts = buffer.episode_starts.reshape(10, venv.num_envs)
    assert not buffer.all_active and (active == 0).any()  # the greedy predators caught some prey
    # A row out of play at step t+1 started "a new episode" there: its return at t does not bootstrap from it.
    assert (starts[1:][active[1:] == 0] == 1).all()
    # The team-block gather of the minibatches carries the same mask as the row gather.
    next(buffer.get(2))
    teams = np.arange(0, buffer.active.shape[0] // 2, 3)
    rows = (teams[:, None] * 2 + np.arange(2)).ravel()
    assert th.equal(buffer._get_team_samples(teams).active, buffer._get_samples(rows).active)


def spec_team_size(task: str) -> int:
    return envs.make_config(task).n_agents


@pytest.mark.parametrize("task", TASKS)
def test_a_frozen_policy_inside_the_env_acts_as_predict(task, tmp_path):
    spec = get_task(task)
    team = envs.make_vec_env(task, 3, seed=0)
    model = RGRPPO("RGRPolicy", team, n_steps=4, batch_size=team.num_envs, seed=0, device="cpu", policy_kwargs=TINY)
    model.save(tmp_path / "team.zip")
    frozen = FrozenPolicy(tmp_path / "team.zip")
    assert side_of_env_name(frozen.env_name) == (task, spec.sides[0]) and task_of_env_name(frozen.env_name) == task
    seen = []

    def watching(obs):
        seen.append({k: v.copy() for k, v in obs.items()})
        return frozen(obs)

    opps = envs.make_vec_env(task, 3, learner=spec.sides[1], seed=0, opponent_policy=watching, monitor=False)
    opps.reset()
    for _ in range(5):
        opps.step(np.zeros(opps.num_envs, dtype=np.int64))
    assert len(seen) == 5 and all(obs[layout.SELF].shape[0] == 3 * spec_team_size(task) for obs in seen)
    for obs in seen:
        assert np.array_equal(frozen(obs), model.predict(obs, deterministic=True)[0])
    # Another team size: the frozen policy builds one for it, as load_for_env would.
    big = envs.make_vec_env(task, 2, 4, 4, learner=spec.sides[1], opponent_policy=frozen, monitor=False)
    big.reset()
    big.step(np.zeros(big.num_envs, dtype=np.int64))
    assert len(frozen._policies) == 2


def test_bad_sides_and_policies_raise_one_clear_line():
    with pytest.raises(ValueError, match="has no side 'wolves'"):
        envs.make_vec_env("predator-prey", 2, learner="wolves")
    with pytest.raises(ValueError, match="needs backend='native'"):
        envs.make_vec_env("predator-prey", 2, learner="prey", backend="supersuit")
    venv = envs.make_vec_env("predator-prey", 2, learner="prey", opponent_policy=lambda obs: np.zeros(3, int))
    venv.reset()
    with pytest.raises(ValueError, match="opponent_policy: expected 10 actions"):
        venv.step(np.zeros(venv.num_envs, dtype=np.int64))


def test_recipes_and_envs_name_the_same_sides():
    from sb3_rgr import recipes

    assert recipes.SIDES == {task: get_task(task).sides for task in TASKS}


MODELS = Path(__file__).resolve().parents[1] / "models"
PP_MODEL, DA_MODEL = str(MODELS / "predator-prey_cpf-rgr_5v2.zip"), str(MODELS / "defender-attacker_cpf-rgr_2v3.zip")


@pytest.mark.parametrize("args, reason", [
    (["--learn", "wolves"], "invalid choice 'wolves' for argument '--learn'"),
    (["--learn", "attackers"], "--learn attackers: predator-prey has the sides predators and prey"),
    (["--learn", "prey", "--reward", "individual"], "--reward individual: the prey are paid the opposite"),
    (["--learn", "prey", "--backend", "supersuit"], "--learn prey needs --backend native"),
    (["--opponent-policy", PP_MODEL], f"--opponent-policy {PP_MODEL} plays the predators; the predators learn"),
    (["--learn", "prey", "--opponent-policy", DA_MODEL], f"{DA_MODEL} plays defender-attacker, not predator-prey"),
    (["--task", "defender-attacker", "--learn", "defenders", "--opponent-policy", DA_MODEL],
     "plays the defenders; the defenders learn against a policy of the attackers"),
    (["--learn", "prey", "--opponent-policy", str(MODELS / "none.zip")], "no such run folder or model file"),
])
def test_bad_sides_and_opponent_files_exit_with_one_line(run_main, args, reason):
    import train as script

    status, err = run_main(script.main, args)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error: ") and reason in lines[0], err
