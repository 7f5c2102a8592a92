"""RGRPPO: team buffer, the misuse error of plain PPO, the minimal train() diff, equality with PPO's
update, the prediction loss, the intrinsic reward, the team-wise timeout bootstrap, seeding,
save / load, size transfer and a short learning check."""

from __future__ import annotations

import copy
import difflib
import inspect
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnvWrapper

from envs import make_vec_env
from envs.scripted import random_actions
from sb3_rgr import layout
from sb3_rgr.intrinsic import intrinsic_reward, prediction_loss
from sb3_rgr.policies import RGRPolicy
from sb3_rgr.rgr_ppo import RGRPPO, TeamDictRolloutBuffer
from sb3_rgr.transfer import load_into

th.set_num_threads(1)
TINY = dict(hidden_dim=8, n_hops=2)


def pp_env(n_envs: int = 4, n: int = 3, m: int = 1, seed: int = 0, **options):
    return make_vec_env("predator-prey", n_envs, n_agents=n, n_opponents=m, seed=seed, **options)


def tiny_model(env, **kwargs) -> RGRPPO:
    defaults = dict(n_steps=8, batch_size=2 * env.num_envs, n_epochs=2, seed=0, device="cpu", policy_kwargs=TINY)
    return RGRPPO("RGRPolicy", env, **{**defaults, **kwargs})


def collect(model: RGRPPO) -> None:
    """One rollout into model.rollout_buffer, as learn() would do it."""
    _, callback = model._setup_learn(model.n_steps * model.n_envs, None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)


class Recorder(VecEnvWrapper):
    """Keeps the env's own (extrinsic) rewards, dones and infos of every step."""

    def __init__(self, venv):
        super().__init__(venv)
        self.rewards, self.dones, self.infos = [], [], []

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.rewards.append(rewards.copy())
        self.dones.append(dones.copy())
        self.infos.append(infos)
        return obs, rewards, dones, infos


def test_defaults_follow_the_paper():
    model = RGRPPO("RGRPolicy", pp_env(n_envs=2), device="cpu")
    defaults = (model.vf_coef, model.ent_coef, model.n_steps, model.beta, model.intrinsic_sign)
    assert defaults == (0.5, 0.01, 128, 0.01, -1.0)
    assert isinstance(model.rollout_buffer, TeamDictRolloutBuffer) and isinstance(model.policy, RGRPolicy)
    # default batch_size: one 32nd of the rollout in whole teams
    assert model.batch_size == 2 * 3 * 128 // 32 and model.batch_size % 3 == 0


def test_minibatches_are_whole_teams_covering_the_rollout():
    env = pp_env(n_envs=4)
    model = tiny_model(env)
    collect(model)
    seen = []
    for batch in model.rollout_buffer.get(6):
        team = batch.observations[layout.TEAM].view(-1, 3, 2)
        assert th.all(team == team[:, :1])
        assert batch.pred_targets.shape == (6, 1, 2) and batch.pred_mask.shape == (6, 1)
        seen.append(batch.observations[layout.SELF])
    rows = th.cat(seen)
    assert rows.shape[0] == 8 * 12
    stored = model.rollout_buffer.observations[layout.SELF]
    assert th.equal(th.sort(rows, dim=0).values, th.sort(th.as_tensor(stored), dim=0).values)
    with pytest.raises(ValueError, match="multiple of the team size N=3"):
        next(model.rollout_buffer.get(4))
    with pytest.raises(ValueError, match="multiple of the team size N=3"):
        tiny_model(env, batch_size=10)


def test_team_block_gather_matches_the_row_gather():
    model = tiny_model(pp_env(n_envs=4))
    collect(model)
    buffer = model.rollout_buffer
    next(buffer.get(6))  # flattens the arrays
    teams = np.array([5, 0, 31, 7])
    rows = (teams[:, None] * 3 + np.arange(3)).ravel()
    fast, slow = buffer._get_team_samples(teams), buffer._get_samples(rows)
    for name in fast._fields:
        got, want = getattr(fast, name), getattr(slow, name)
        if want is None:  # ``active`` while every row is in play
            assert got is None, name
            continue
        pairs = [(got[k], want[k]) for k in want] if isinstance(want, dict) else [(got, want)]
        for a, b in pairs:
            assert a.dtype == b.dtype and a.shape == b.shape and th.equal(a, b), name


def test_plain_ppo_with_the_stock_buffer_fails_on_its_first_minibatch():
    model = PPO(RGRPolicy, pp_env(n_envs=4), n_steps=8, batch_size=12, seed=0, device="cpu", policy_kwargs=TINY)
    with pytest.raises(ValueError, match="mixes teams.*TeamDictRolloutBuffer"):
        model.learn(8 * 12)
    assert model._n_updates == 0


def test_train_is_a_small_diff_of_ppo_train():
    ppo = inspect.getsource(PPO.train).splitlines()
    ours = inspect.getsource(RGRPPO.train).splitlines()
    changed = [
        line for line in difflib.unified_diff(ppo, ours, lineterm="", n=0)
        if line[:1] in "+-" and not line.startswith(("+++", "---"))
    ]
    # 18 lines for the prediction loss and the gradient reducer, 8 for the rows out of play.
    assert 0 < len(changed) <= 26, "\n".join(changed)
    assert any("prediction_loss" in line for line in changed)
    assert any("row_mean(" in line and "rollout_data.active" in line for line in changed)
    assert any("self.gradient_reducer()" in line for line in changed)


def test_pred_coef_zero_beta_zero_gives_ppos_update():
    env = pp_env(n_envs=4)
    ours = tiny_model(env, pred_coef=0.0, beta=0.0)
    collect(ours)
    ours.train()  # a first update, so that the comparison starts from a non-trivial optimizer state
    collect(ours)
    ppo = PPO(
        RGRPolicy, env, n_steps=8, batch_size=ours.batch_size, n_epochs=2, seed=0, device="cpu", policy_kwargs=TINY,
        rollout_buffer_class=TeamDictRolloutBuffer, ent_coef=0.01, learning_rate=1e-4, gae_lambda=0.95,
    )
    ppo.policy.load_state_dict(ours.policy.state_dict())
    # a deep copy: Optimizer.load_state_dict keeps the given state tensors, and Adam updates them in place
    ppo.policy.optimizer.load_state_dict(copy.deepcopy(ours.policy.optimizer.state_dict()))
    ppo.rollout_buffer = copy.deepcopy(ours.rollout_buffer)
    ppo.set_logger(configure(None, [""]))
    for key in ("n_epochs", "batch_size", "vf_coef", "ent_coef", "max_grad_norm", "gamma", "gae_lambda"):
        assert getattr(ppo, key) == getattr(ours, key), key
    ppo._current_progress_remaining = ours._current_progress_remaining
    np.random.seed(7)  # noqa: NPY002 (SB3's buffers shuffle with the global generator)
    ours.train()
    np.random.seed(7)  # noqa: NPY002
    ppo.train()
    for (name, a), (_, b) in zip(ours.policy.state_dict().items(), ppo.policy.state_dict().items()):
        assert th.equal(a, b), name
    assert "train/pred_loss" in ours.logger.name_to_value


@pytest.mark.slow
def test_prediction_loss_decreases_when_trained_alone():
    env = pp_env(n_envs=8, n=5, m=2)
    model = tiny_model(env, n_steps=32, batch_size=80, policy_kwargs=dict(hidden_dim=16))
    collect(model)
    buffer = model.rollout_buffer
    assert buffer.pred_mask.sum() > 0

    def loss_over_rollout() -> float:
        with th.no_grad():
            losses = [
                prediction_loss(model.policy.predict_opponents(b.observations), b.pred_targets, b.pred_mask).item()
                for b in buffer.get(640)
            ]
        return float(np.mean(losses))

    before = loss_over_rollout()
    optimizer = th.optim.Adam(model.policy.parameters(), lr=3e-3)
    for _ in range(80):
        for batch in buffer.get(160):
            predictions = model.policy.predict_opponents(batch.observations)
            loss = prediction_loss(predictions, batch.pred_targets, batch.pred_mask)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    after = loss_over_rollout()
    assert after < 0.5 * before, (before, after)


def test_rewards_intrinsic_term_and_team_wise_timeout_bootstrap():
    gamma = 0.9
    runs = {}
    for beta in (0.0, 0.5):
        env = Recorder(pp_env(n_envs=4, max_cycles=3))
        model = tiny_model(env, beta=beta, gamma=gamma)
        collect(model)
        runs[beta] = (env, model)
    env, model = runs[0.0]
    buffer = model.rollout_buffer
    truncated = 0
    for t in range(model.n_steps):
        expected = env.rewards[t].copy()
        infos = env.infos[t]
        rows = [i for i in range(12) if infos[i].get("TimeLimit.truncated", False)]
        if rows:
            teams = sorted({i // 3 for i in rows})
            team_rows = [3 * k + j for k in teams for j in range(3)]
            terminal = {k: np.stack([infos[i]["terminal_observation"][k] for i in team_rows]) for k in layout.KEYS}
            with th.no_grad():
                values = model.policy.predict_values(obs_as_tensor(terminal, "cpu")).numpy().ravel()
            for i in rows:
                expected[i] += gamma * values[team_rows.index(i)]
            truncated += len(rows)
        np.testing.assert_allclose(buffer.rewards[t], expected, rtol=1e-6, atol=1e-6)
    assert truncated > 0

    env_b, model_b = runs[0.5]
    buffer_b = model_b.rollout_buffer
    np.testing.assert_array_equal(buffer_b.actions, buffer.actions)
    r_in_all = []
    for t in range(model.n_steps):
        obs = {k: th.as_tensor(v[t]) for k, v in buffer_b.observations.items()}
        with th.no_grad():
            predictions = model_b.policy.predict_opponents(obs)
        targets, mask = th.as_tensor(buffer_b.pred_targets[t]), th.as_tensor(buffer_b.pred_mask[t])
        r_in = intrinsic_reward(predictions, targets, mask)
        np.testing.assert_allclose(buffer_b.rewards[t] - buffer.rewards[t], -0.5 * r_in.numpy(), rtol=1e-5, atol=1e-6)
        r_in_all.append(r_in.mean().item())
        # the targets: the next observation, or the terminal observation of a done row
        done = env_b.dones[t]
        if t + 1 < model.n_steps:
            nxt = {k: v[t + 1].copy() for k, v in buffer_b.observations.items()}
            for i in np.flatnonzero(done):
                for k in nxt:
                    nxt[k][i] = env_b.infos[t][i]["terminal_observation"][k]
            targets, mask = layout.prediction_targets({k: v[t] for k, v in buffer_b.observations.items()}, nxt)
            np.testing.assert_allclose(buffer_b.pred_targets[t], targets, atol=1e-6)
            np.testing.assert_array_equal(buffer_b.pred_mask[t], mask)
    assert np.mean(r_in_all) > 0
    assert model_b.logger.name_to_value["rollout/intrinsic_reward"] == pytest.approx(np.mean(r_in_all), rel=1e-4)
    # episode statistics stay on the extrinsic reward
    assert len(model.ep_info_buffer) > 0
    assert [e["r"] for e in model_b.ep_info_buffer] == [e["r"] for e in model.ep_info_buffer]


def test_transfer_skips_prediction_and_intrinsic_reward():
    model = tiny_model(pp_env(n_envs=2), policy_kwargs=dict(TINY, opponent_graph=False))
    model.learn(2 * 8 * 6)
    assert "train/pred_loss" not in model.logger.name_to_value
    assert "rollout/intrinsic_reward" not in model.logger.name_to_value
    assert model.rollout_buffer.pred_mask.sum() == 0
    rgr = tiny_model(pp_env(n_envs=2))
    rgr.learn(2 * 8 * 6)
    assert "train/pred_loss" in rgr.logger.name_to_value


def flat_parameters(model: RGRPPO) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def test_seeded_runs_are_identical_on_cpu():
    runs = []
    for seed in (0, 0, 1):
        model = tiny_model(pp_env(n_envs=2, seed=seed), seed=seed)
        model.learn(2 * 8 * 6)
        runs.append(flat_parameters(model))
    assert th.equal(runs[0], runs[1])
    assert not th.equal(runs[0], runs[2])


@pytest.mark.slow
def test_save_then_load_in_a_fresh_process_gives_identical_actions(tmp_path):
    env = pp_env(n_envs=3)
    model = tiny_model(env, policy_kwargs=dict(TINY, comm_range=1.5))
    model.learn(8 * 9)
    model.save(tmp_path / "model.zip")
    obs = env.reset()
    np.savez(tmp_path / "obs.npz", **obs)
    actions, _ = model.predict(obs, deterministic=True)
    script = textwrap.dedent(
        f"""
        import numpy as np, torch
        torch.set_num_threads(1)
        from sb3_rgr.rgr_ppo import RGRPPO
        model = RGRPPO.load({str(tmp_path / "model.zip")!r}, device="cpu")
        assert model.policy.features_extractor.comm_range == 1.5
        obs = dict(np.load({str(tmp_path / "obs.npz")!r}))
        np.save({str(tmp_path / "actions.npy")!r}, model.predict(obs, deterministic=True)[0])
        """
    )
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-c", script], check=True, cwd=repo, env={**os.environ, "PYTHONPATH": repo})
    np.testing.assert_array_equal(np.load(tmp_path / "actions.npy"), actions)


def test_weights_load_into_other_team_sizes(tmp_path):
    small = tiny_model(pp_env(n_envs=2, n=3, m=1), policy_kwargs=dict(TINY, n_heads=2))
    small.learn(8 * 6)
    small.save(tmp_path / "small.zip")
    big_env = pp_env(n_envs=2, n=5, m=2)
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        RGRPPO.load(tmp_path / "small.zip", env=big_env)
    big = RGRPPO.load_for_env(tmp_path / "small.zip", big_env, n_steps=8, batch_size=10, device="cpu")
    assert big.policy.features_extractor.communication.n_heads == 2
    for a, b in zip(small.policy.state_dict().values(), big.policy.state_dict().values()):
        assert th.equal(a, b)
    big.learn(8 * 10)
    other = tiny_model(big_env, policy_kwargs=dict(TINY, n_heads=2))
    load_into(other, small.policy.state_dict())
    assert th.equal(flat_parameters(other), flat_parameters(small))
    with pytest.raises(ValueError, match="other policy kwargs"):
        load_into(tiny_model(big_env, policy_kwargs=dict(hidden_dim=4)), tmp_path / "small.zip")
    with pytest.raises(ValueError, match="differ from the saved"):
        RGRPPO.load_for_env(tmp_path / "small.zip", big_env, policy_kwargs=dict(hidden_dim=4))


def mean_return(act, n_envs: int = 32, episodes: int = 64, seed: int = 1234) -> float:
    env = pp_env(n_envs=n_envs, seed=seed)
    obs, returns = env.reset(), []
    while len(returns) < episodes:
        obs, _, _, infos = env.step(act(obs))
        returns += [infos[i]["episode"]["r"] for i in range(0, len(infos), 3) if "episode" in infos[i]]
    return float(np.mean(returns))


@pytest.mark.slow
def test_short_training_clearly_beats_a_random_team():
    rng = np.random.default_rng(0)
    random_return = mean_return(lambda obs: random_actions(len(obs[layout.SELF]), rng))
    env = pp_env(n_envs=16, n=3, m=1, seed=0)
    model = RGRPPO(
        "RGRPolicy", env, learning_rate=1e-3, n_steps=64, batch_size=768, seed=0, device="cpu",
        policy_kwargs=dict(hidden_dim=32),
    )
    model.learn(250_000)
    trained_return = mean_return(lambda obs: model.predict(obs, deterministic=True)[0])
    assert trained_return > random_return + 4.0, (random_return, trained_return)
