"""Both teams as learners: the opponents' observations (the mirror property), learned moves, the opponents' reward
table and the two-teams PettingZoo env."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import envs
from envs.core import BatchedTask
from envs.tasks import get_task, make_config
from sb3_rgr import layout

TASKS = ("predator-prey", "defender-attacker")


def make_task(task: str, n: int, m: int, n_envs: int = 1, seed: int = 0, **options) -> BatchedTask:
    """A reset batched task with ``n`` agents and ``m`` opponents."""
    t = get_task(task).task_cls(make_config(task, n, m, **options), n_envs)
    for e in range(n_envs):
        t.seed(e, seed + e)
    t.reset(np.arange(n_envs))
    return t


def place(t: BatchedTask, agents, opponents, agent_vel=None, opp_vel=None, alive=None) -> BatchedTask:
    """Write a hand-made state into game 0 of ``t``."""
    t.agent_pos[0] = agents
    t.opp_pos[0] = opponents
    t.agent_vel[0] = 0.0 if agent_vel is None else agent_vel
    t.opp_vel[0] = 0.0 if opp_vel is None else opp_vel
    t.alive[0] = True if alive is None else alive
    return t


def swapped(t: BatchedTask) -> BatchedTask:
    """The same state with the roles swapped: ``t``'s opponents are the agents, its agents the opponents."""
    task = "defender-attacker" if "DefenderAttacker" in type(t).__name__ else "predator-prey"
    s = make_task(task, t.n_opponents, t.n_agents, t.n_envs)
    s.agent_pos[:], s.agent_vel[:] = t.opp_pos, t.opp_vel
    s.opp_pos[:], s.opp_vel[:] = t.agent_pos, t.agent_vel
    s.team_key[:], s.t[:] = t.team_key, t.t
    return s


STATE = {  # three agents, two opponents, everywhere in the arena, all moving
    "agents": [[-1.2, 0.4], [0.3, -0.7], [1.1, 1.5]],
    "opponents": [[0.0, 0.0], [-0.5, 1.3]],
    "agent_vel": [[0.2, -0.1], [0.0, 0.9], [-0.6, 0.3]],
    "opp_vel": [[1.0, 0.5], [-0.2, -1.1]],
}


def assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        assert a[k].dtype == np.float32 and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("task", TASKS)
def test_mirror_property_on_a_hand_made_state(task):
    t = place(make_task(task, 3, 2), **STATE)
    t.t[0] = 7
    s = swapped(t)
    # Each side seen from the opponents' side is the other side seen from the team's side, element by element.
    assert_same(t.observe_opponents(), s.observe())
    assert_same(s.observe_opponents(), t.observe())
    obs = t.observe_opponents()
    assert obs[layout.OPPONENTS].shape == (2, 3, t.entity_dim) and obs[layout.ALLIES].shape == (2, 1, t.entity_dim)
    np.testing.assert_allclose(obs[layout.OPPONENTS][1, 2, layout.POS], np.subtract([1.1, 1.5], [-0.5, 1.3]),
                               atol=1e-6)


@pytest.mark.parametrize("task", TASKS)
def test_removed_opponents_are_masked_and_zero(task):
    t = place(make_task(task, 3, 3), STATE["agents"], [[0.0, 0.0], [-0.5, 1.3], [1.5, -1.5]],
              STATE["agent_vel"], [[1.0, 0.5], [0.0, 0.0], [0.3, 0.3]], alive=[True, False, True])
    obs, mirror = t.observe_opponents(), swapped(t).observe()
    removed = 1
    for k in (layout.SELF, layout.ALLIES, layout.ALLIES_MASK, layout.OPPONENTS, layout.OPPONENTS_MASK):
        assert not obs[k][removed].any(), k
    np.testing.assert_array_equal(obs[layout.TEAM], mirror[layout.TEAM])  # the side still groups by game
    # The others see it as a masked, zero ally and everything else as the mirrored team does.
    for j in (0, 2):
        col = removed - (removed > j)  # its column in j's allies table
        expected = np.ones(2, np.float32)
        expected[col] = 0.0
        np.testing.assert_array_equal(obs[layout.ALLIES_MASK][j], expected)
        assert not obs[layout.ALLIES][j, col].any()
        keep = np.arange(2) != col
        np.testing.assert_array_equal(obs[layout.ALLIES][j, keep], mirror[layout.ALLIES][j, keep])
        for k in (layout.SELF, layout.OPPONENTS, layout.OPPONENTS_MASK):
            np.testing.assert_array_equal(obs[k][j], mirror[k][j], err_msg=k)


def test_observe_opponents_of_some_games_and_the_single_opponent():
    t = make_task("defender-attacker", 2, 3, n_envs=4)
    every = t.observe_opponents()
    part = t.observe_opponents(np.array([3, 1]))
    rows = np.r_[9:12, 3:6]
    for k, v in part.items():
        np.testing.assert_array_equal(v, every[k][rows], err_msg=k)
    one = make_task("predator-prey", 1, 1).observe_opponents()
    assert one[layout.ALLIES].shape == (1, 0, layout.ENTITY_DIM) and one[layout.OPPONENTS].shape == (1, 1, 7)


@pytest.mark.parametrize("task", TASKS)
def test_learned_moves_obey_the_opponents_accel_and_speed_cap(task):
    t = place(make_task(task, 2, 2), [[-1.5, -1.5], [-1.5, 1.5]], [[-1.8, 0.0], [1.0, -1.0]], alive=[True, False])
    cfg = t.config
    agents_before = t.agent_pos.copy()
    t.step(np.zeros((1, 2), np.int64), np.array([[2, 4]]))  # +x for the live one, +y for the removed one
    np.testing.assert_allclose(t.opp_vel[0, 0], [cfg.opponent_accel * cfg.dt, 0.0])
    np.testing.assert_allclose(t.opp_pos[0, 0], [-1.8 + cfg.opponent_accel * cfg.dt**2, 0.0])
    np.testing.assert_array_equal(t.opp_pos[0, 1], [1.0, -1.0])  # a removed opponent does not move
    np.testing.assert_array_equal(t.agent_pos, agents_before)  # standing agents stay put
    speeds = []
    for _ in range(12):
        t.step(np.zeros((1, 2), np.int64), np.array([[2, 2]]))
        speeds.append(np.hypot(*t.opp_vel[0, 0]))
    assert max(speeds) <= cfg.opponent_max_speed + 1e-12
    assert speeds[-1] == pytest.approx(cfg.opponent_max_speed)
    np.testing.assert_array_equal(t.opp_pos[0, 1], [1.0, -1.0])


@pytest.mark.parametrize("task", TASKS)
def test_scripted_step_unchanged_when_opponent_actions_is_none(task):
    a = make_task(task, 4, 3, n_envs=3, seed=5)
    b = copy.deepcopy(a)
    rng = np.random.default_rng(0)
    for _ in range(60):
        moves = rng.integers(5, size=(3, 4))
        out_a, out_b = a.step(moves), b.step(moves, opponent_actions=None)
        for k in out_a:
            np.testing.assert_array_equal(out_a[k], out_b[k], err_msg=k)
        for name in ("agent_pos", "agent_vel", "opp_pos", "opp_vel", "alive", "t"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        done = np.flatnonzero(out_a["terminated"] | out_a["truncated"])
        a.reset(done)
        b.reset(done)
    assert_same(a.observe_opponents(), b.observe_opponents())


def step_still(t: BatchedTask) -> dict:
    """One step where nobody accelerates (learned no-op moves on both sides)."""
    return t.step(np.zeros((1, t.n_agents), np.int64), np.zeros((1, t.n_opponents), np.int64))


def test_outcome_table_a_capture_then_zero_for_the_removed():
    t = place(make_task("predator-prey", 3, 2), [[0.0, 0.0], [1.5, 1.5], [-1.5, 1.5]], [[0.1, 0.0], [0.0, -1.0]])
    out = step_still(t)
    assert out["captures"][0] == 1 and not out["terminated"][0]
    d = 1.0  # the prey left to the nearest predator
    team = 1.0 - 0.1 * d
    np.testing.assert_allclose(out["reward"][0], [team] * 3, rtol=1e-6)
    np.testing.assert_allclose(out["opponent_reward"][0], [-team, -team], rtol=1e-6)  # the caught one pays too
    np.testing.assert_array_equal(out["opponent_reward"], -out["reward"][:, :2])  # zero-sum, exactly
    table = t.opponent_outcomes()
    assert out["opponent_reward"][0, 1] == pytest.approx(table["capture"] + t.config.distance_coef * d)
    out = step_still(t)
    assert out["opponent_reward"][0, 0] == 0.0  # removed before this step
    assert out["opponent_reward"][0, 1] == pytest.approx(0.1 * d)


def test_outcome_table_all_caught():
    t = place(make_task("predator-prey", 3, 2), [[0.0, 0.0], [1.0, 1.0], [-1.5, 1.5]], [[0.1, 0.0], [1.0, 1.1]])
    out = step_still(t)
    assert out["success"][0] and out["terminated"][0]
    np.testing.assert_allclose(out["reward"][0], [12.0] * 3)
    np.testing.assert_allclose(out["opponent_reward"][0], [-12.0, -12.0])
    table = t.opponent_outcomes()
    assert 2 * table["capture"] + table["all_caught"] == -12.0


def test_outcome_table_a_breach_on_defender_attacker():
    t = place(make_task("defender-attacker", 2, 3), [[1.5, 1.5], [-1.5, 1.5]],
              [[0.2, 0.0], [0.0, -1.0], [1.0, 0.0]], alive=[True, True, False])
    out = step_still(t)
    assert out["failure"][0] and out["terminated"][0] and not out["success"][0]
    shaping = (np.hypot(1.3, 1.5) + np.hypot(1.5, 2.5)) / 2  # the alive attackers' nearest defender
    np.testing.assert_allclose(out["reward"][0], [-10.0 - 0.1 * shaping] * 2, rtol=1e-6)
    np.testing.assert_allclose(out["opponent_reward"][0], [10.0 + 0.1 * shaping] * 2 + [0.0], rtol=1e-6)
    assert t.opponent_outcomes()["base_reached"] == 10.0


@pytest.mark.parametrize("task", TASKS)
def test_outcome_table_a_time_out(task):
    t = place(make_task(task, 2, 2, max_cycles=1), [[1.5, 1.5], [-1.5, 1.5]], [[1.5, -1.5], [1.5, -0.5]])
    out = step_still(t)
    assert out["truncated"][0] and not out["terminated"][0]
    shaping = 0.1 * (3.0 + 2.0) / 2
    np.testing.assert_allclose(out["reward"][0], [-shaping] * 2, rtol=1e-6)
    np.testing.assert_allclose(out["opponent_reward"][0], [shaping] * 2, rtol=1e-6)
    assert t.opponent_outcomes()["time_out"] == 0.0


def test_the_individual_team_reward_leaves_the_opponents_table():
    states = ([[0.0, 0.0], [1.5, 1.5], [-1.5, 1.5]], [[0.1, 0.0], [0.0, -1.0]])
    team, individual = (place(make_task("predator-prey", 3, 2, reward=r), *states) for r in ("team", "individual"))
    np.testing.assert_array_equal(step_still(team)["opponent_reward"], step_still(individual)["opponent_reward"])


@pytest.mark.parametrize("bad,why", [
    (np.zeros((1, 3), np.int64), "shape"), (np.zeros(2, np.int64), "shape"), (np.array([[0, 5]]), "outside"),
    (np.array([[-2, 0]]), "outside"), (np.array([[0.5, 1.0]]), "integers"),
])
def test_bad_opponent_actions_raise_one_clear_line(bad, why):
    t = make_task("predator-prey", 2, 2)
    before = t.opp_pos.copy()
    with pytest.raises(ValueError, match=why) as err:
        t.step(np.zeros((1, 2), np.int64), bad)
    assert "\n" not in str(err.value) and str(err.value).startswith("opponent_actions")
    np.testing.assert_array_equal(t.opp_pos, before)
    assert t.t[0] == 0


@pytest.mark.parametrize("task,sizes", [("predator-prey", [(1, 1), (5, 2), (10, 4)]),
                                        ("defender-attacker", [(2, 3), (3, 5)])])
def test_parallel_api(task, sizes):
    for n, m in sizes:
        parallel_api_test(envs.two_teams_env(task, n, m, seed=0), num_cycles=60)


@pytest.mark.parametrize("task,names", [("predator-prey", ["predator_0", "predator_1", "prey_0"]),
                                        ("defender-attacker", ["defender_0", "defender_1", "attacker_0"])])
def test_two_teams_env_names_spaces_and_seeding(task, names):
    env = envs.two_teams_env(task, 2, 1, seed=3)
    assert env.possible_agents == names
    assert env.metadata["name"] == f"{task.replace('-', '_')}_two_teams_v0"
    assert layout.check_space(env.observation_space(names[0])) == (2, 1)
    assert layout.check_space(env.observation_space(names[-1])) == (1, 2)
    first, _ = env.reset()
    again, _ = envs.two_teams_env(task, 2, 1).reset(seed=3)
    for a in names:
        assert env.observation_space(a).contains(first[a])
        for k in first[a]:
            np.testing.assert_array_equal(first[a][k], again[a][k])
    with pytest.raises(ValueError, match="unknown option"):
        envs.two_teams_env(task, 2, 1, prey_speed=2.0)


def test_a_removed_opponent_leaves_the_agents_terminated():
    env = envs.two_teams_env("predator-prey", 2, 2, seed=0)
    env.reset()
    place(env._task, [[0.0, 0.0], [1.5, 1.5]], [[0.1, 0.0], [-1.5, -1.5]])
    obs, rewards, terms, truncs, _ = env.step({a: 0 for a in env.agents})
    assert terms == {"predator_0": False, "predator_1": False, "prey_0": True, "prey_1": False}
    assert not any(truncs.values())
    assert env.agents == ["predator_0", "predator_1", "prey_1"]
    assert rewards["prey_0"] == rewards["prey_1"] == -rewards["predator_0"] < 0
    assert not obs["prey_0"][layout.SELF].any() and not obs["prey_0"][layout.OPPONENTS_MASK].any()
    assert obs["predator_0"][layout.OPPONENTS_MASK].tolist() == [0.0, 1.0]
    assert obs["prey_1"][layout.ALLIES_MASK].tolist() == [0.0]
    _, rewards, *_ = env.step({a: 0 for a in env.agents} | {"prey_0": 4})  # a left agent's move is ignored
    assert set(rewards) == set(env.agents)


def test_two_teams_env_bad_actions_raise():
    env = envs.two_teams_env("defender-attacker", 2, 3, seed=0)
    env.reset()
    moves = {a: 0 for a in env.agents}
    for bad, why in [({**moves, "attacker_1": 5}, "outside"), ({**moves, "attacker_9": 0}, "unknown agents"),
                     ({k: v for k, v in moves.items() if k != "attacker_2"}, "missing")]:
        with pytest.raises(ValueError, match=why) as err:
            env.step(bad)
        assert "\n" not in str(err.value)
