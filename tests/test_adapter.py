"""The flat-observation adapter on mpe2's simple_tag: layout, scripted opponents, SuperSuit + RGRPPO."""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
import types

import numpy as np
import pytest
import torch as th
from pettingzoo.test import parallel_api_test

from sb3_rgr import adapters, layout
from sb3_rgr.adapters import (
    FlatLayout,
    FlatLayoutAdapter,
    flee_policy,
    simple_tag_adapter,
    simple_tag_module,
    supersuit_vec_env,
)
from sb3_rgr.rgr_ppo import RGRPPO

th.set_num_threads(1)


def world(adapter: FlatLayoutAdapter):
    return adapter.env.unwrapped.world


def test_simple_tag_observations_follow_the_layout():
    adapter = simple_tag_adapter(num_good=2, num_adversaries=3, num_obstacles=2)
    assert adapter.possible_agents == ["adversary_0", "adversary_1", "adversary_2"]
    assert adapter.others == ["agent_0", "agent_1"]
    assert layout.check_space(adapter.observation_space("adversary_0")) == (3, 2)
    obs, _ = adapter.reset(seed=3)
    for _ in range(4):  # move, so that velocities are nonzero
        obs, *_ = adapter.step({a: 2 for a in adapter.agents})
    agents = {a.name: a for a in world(adapter).agents}
    teams = {tuple(o[layout.TEAM]) for o in obs.values()}
    assert len(teams) == 1 and next(iter(teams))[1] == 4.0
    for i in range(3):
        me = agents[f"adversary_{i}"]
        o = obs[f"adversary_{i}"]
        np.testing.assert_allclose(o[layout.SELF], np.r_[me.state.p_pos, me.state.p_vel], atol=1e-6)
        mates = [agents[f"adversary_{j}"] for j in range(3) if j != i]
        np.testing.assert_allclose(o[layout.ALLIES][:, :2], [m.state.p_pos - me.state.p_pos for m in mates], atol=1e-6)
        assert np.all(o[layout.ALLIES][:, layout.VEL] == 0)  # simple_tag does not show adversary velocities
        rel = o[layout.ALLIES][:, :2]
        np.testing.assert_allclose(o[layout.ALLIES], layout.entity_rows(rel, np.zeros_like(rel)))
        prey = [agents[f"agent_{g}"] for g in range(2)]
        prey_rel = [p.state.p_pos - me.state.p_pos for p in prey]
        np.testing.assert_allclose(o[layout.OPPONENTS][:, :2], prey_rel, atol=1e-6)
        np.testing.assert_allclose(o[layout.OPPONENTS][:, layout.VEL], [p.state.p_vel for p in prey], atol=1e-6)
        dist = np.linalg.norm(prey_rel, axis=-1)
        np.testing.assert_allclose(o[layout.OPPONENTS][:, layout.DIST], dist, atol=1e-5)
        np.testing.assert_allclose(o[layout.OPPONENTS][:, layout.DIR], prey_rel / dist[:, None], atol=1e-5)
        assert np.all(o[layout.OPPONENTS_MASK] == 1) and np.all(o[layout.ALLIES_MASK] == 1)
        assert adapter.observation_space(f"adversary_{i}").contains(o)
        # The obstacles are the landmarks: their rows' positions are mpe2's landmark columns of the observation.
        flat = adapter.env.unwrapped.observe(f"adversary_{i}")
        np.testing.assert_array_equal(o[layout.LANDMARKS][:, layout.POS], flat[4:8].reshape(2, 2))
        obstacles = [lm.state.p_pos - me.state.p_pos for lm in world(adapter).landmarks]
        np.testing.assert_allclose(o[layout.LANDMARKS][:, layout.POS], obstacles, atol=1e-6)
        rows = layout.entity_rows(flat[4:8].reshape(2, 2), np.zeros((2, 2)))
        np.testing.assert_array_equal(o[layout.LANDMARKS], rows)
        np.testing.assert_allclose(o[layout.LANDMARKS], layout.landmark_rows(
            [lm.state.p_pos for lm in world(adapter).landmarks], me.state.p_pos), atol=1e-6)
        assert np.all(o[layout.LANDMARKS][:, layout.VEL] == 0) and np.all(o[layout.LANDMARKS_MASK] == 1)


def test_the_obstacles_can_be_dropped_for_a_run_without_landmarks():
    runs = []
    for landmarks in (True, False):
        adapter = simple_tag_adapter(num_obstacles=3, landmarks=landmarks)
        assert layout.landmark_count(adapter.observation_space("adversary_0")) == (3 if landmarks else 0)
        obs, _ = adapter.reset(seed=5)
        for _ in range(3):
            obs, *_ = adapter.step({a: 4 for a in adapter.agents})
        runs.append(obs)
    with_table, dropped = runs
    for agent, o in dropped.items():
        assert set(o) == set(layout.KEYS)  # the same world, observed without its obstacles
        assert all(np.array_equal(o[key], with_table[agent][key]) for key in layout.KEYS)
    assert layout.LANDMARKS not in simple_tag_adapter(num_obstacles=0).observation_space("adversary_0").spaces


@pytest.mark.parametrize("policy,kwargs", [
    ("RGRPolicy", dict(hidden_dim=8, share_features_extractor=False, critic_features="mlp")),
    ("RGRPolicy", dict(hidden_dim=8, opponent_graph=False)),
    ("EntityMLPPolicy", dict(net_arch=[16])),
])
def test_rgrppo_trains_on_simple_tag_with_its_landmarks(policy, kwargs):
    env = supersuit_vec_env(simple_tag_adapter(max_cycles=10), n_envs=2, seed=0)
    model = RGRPPO(policy, env, n_steps=10, batch_size=15, n_epochs=2, seed=0, device="cpu", policy_kwargs=kwargs)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(2 * 60)  # two updates
    after = model.policy.state_dict()
    assert model._n_updates == 4 and len(model.ep_info_buffer) > 0
    assert all(th.isfinite(v).all() for v in after.values())
    if policy == "RGRPolicy":
        landmark_params = [k for k in before if "landmark_attention" in k]
        assert landmark_params and all(not th.equal(before[k], after[k]) for k in landmark_params)
    else:
        # The flat vector ends with the two landmark slots; the first layer's weights on them are trained.
        width = 2 * (layout.ENTITY_DIM + 1)
        first = "mlp_extractor.policy_net.0.weight"
        assert not th.equal(before[first][:, -width:], after[first][:, -width:])


def test_the_other_team_is_driven_inside_and_time_limits_are_flagged():
    adapter = simple_tag_adapter(max_cycles=5)
    adapter.reset(seed=0)
    prey = world(adapter).agents[-1]
    start = prey.state.p_pos.copy()
    for _ in range(5):
        obs, rewards, terms, truncs, infos = adapter.step({a: 0 for a in adapter.agents})
        assert set(obs) == set(rewards) == set(adapter.possible_agents)
    assert not np.allclose(prey.state.p_pos, start)
    assert all(truncs.values()) and all(info["TimeLimit.truncated"] for info in infos.values())
    assert adapter.agents == []


def test_flee_policy_runs_from_the_nearest_adversary():
    act = flee_policy(num_good=1, num_adversaries=2, num_obstacles=0)
    # good agent at the origin; adversaries at +x (near) and -y (far): flee toward -x
    obs = np.array([0, 0, 0, 0, 0.3, 0.0, 0.0, -1.5, 0, 0], dtype=np.float32)
    assert act("agent_0", obs, np.random.default_rng()) == 1
    # near the +y wall with a far adversary below: the wall wins
    obs = np.array([0, 0, 0, 0.95, 0.0, -1.8, 0.0, -1.9, 0, 0], dtype=np.float32)
    assert act("agent_0", obs, np.random.default_rng()) == 3


def test_pettingzoo_parallel_api():
    parallel_api_test(simple_tag_adapter(max_cycles=10, prey="random"), num_cycles=30)


def test_flat_layout_validation():
    with pytest.raises(ValueError, match="velocity entry"):
        FlatLayout(self_pos=0, self_vel=None, allies_pos=[2], allies_vel=[], opponents_pos=[4], opponents_vel=[None])
    with pytest.raises(ValueError, match="at least one opponent"):
        FlatLayout(self_pos=0, self_vel=None, allies_pos=[], allies_vel=[], opponents_pos=[], opponents_vel=[])
    flat = FlatLayout(self_pos=2, self_vel=0, allies_pos=[], allies_vel=[], opponents_pos=[8], opponents_vel=[None])
    with pytest.raises(ValueError, match="2 learners but the layout declares a team of 1"):
        FlatLayoutAdapter(simple_tag_module().parallel_env(), ["adversary_0", "adversary_1"], flat)
    with pytest.raises(ValueError, match="num_agent_neighbors.*would change the observation layout"):
        simple_tag_adapter(num_agent_neighbors=1)


def test_supersuit_vec_env_trains_with_rgrppo_and_seeds_without_env_seed():
    venv = supersuit_vec_env(simple_tag_adapter(max_cycles=10), n_envs=2)
    with pytest.raises(AttributeError):
        venv.seed(0)  # SuperSuit's trap: ConcatVecEnv has no seed()
    obs = venv.reset()
    assert obs[layout.OPPONENTS].shape == (6, 1, layout.ENTITY_DIM)
    keys = obs[layout.TEAM][:, 0].reshape(2, 3)
    assert np.all(keys == keys[:, :1]) and keys[0, 0] != keys[1, 0]  # unseeded copies still differ

    params = []
    for _ in range(2):
        env = supersuit_vec_env(simple_tag_adapter(max_cycles=10), n_envs=2)
        model = RGRPPO("RGRPolicy", env, n_steps=10, batch_size=15, n_epochs=2, seed=5, device="cpu",
                       policy_kwargs=dict(hidden_dim=8))
        model.learn(2 * 60)
        assert "train/pred_loss" in model.logger.name_to_value and len(model.ep_info_buffer) > 0
        params.append(th.cat([p.detach().flatten() for p in model.policy.parameters()]))
    assert th.equal(params[0], params[1])


def _installed(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def test_the_installed_simple_tag_version_is_picked():
    # mpe2 1.2 ships simple_tag_v4 only, 1.1 simple_tag_v3 only; the newest one present wins.
    expected = "mpe2.simple_tag_v4" if _installed("mpe2.simple_tag_v4") else "mpe2.simple_tag_v3"
    assert simple_tag_module().__name__ == expected
    adapter = simple_tag_adapter()
    assert adapter.metadata["name"] == "layout_" + expected.split(".")[1]


def test_the_missing_simple_tag_version_is_used_when_it_appears(monkeypatch):
    """A test double of the version the installed mpe2 lacks, in front of (v4) or behind (v3) the real one."""
    real = simple_tag_module()
    missing = "mpe2.simple_tag_v3" if real.__name__.endswith("v4") else "mpe2.simple_tag_v4"
    calls = []
    double = types.ModuleType(missing)
    double.__spec__ = importlib.machinery.ModuleSpec(missing, None)
    double.parallel_env = lambda **kwargs: calls.append(kwargs) or real.parallel_env(**kwargs)
    monkeypatch.setitem(sys.modules, missing, double)
    newest = double if missing.endswith("v4") else real
    assert simple_tag_module() is newest
    adapter = simple_tag_adapter(num_adversaries=2, max_cycles=7)
    assert adapter.possible_agents == ["adversary_0", "adversary_1"]
    assert calls == ([dict(num_good=1, num_adversaries=2, num_obstacles=2, max_cycles=7, continuous_actions=False)]
                     if newest is double else [])
    monkeypatch.setattr(adapters, "SIMPLE_TAG_MODULES", ("mpe2.simple_tag_v9",))
    with pytest.raises(ImportError, match="none of mpe2.simple_tag_v9; the adapter covers mpe2 1.1 and 1.2"):
        simple_tag_module()
