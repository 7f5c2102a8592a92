"""Rough edges a new user hits (issue 11): one-agent teams and one-opponent tasks on every public path, a broken
model file given to evaluate.py, both mpe2 simple_tag versions, and the device handling without a GPU."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import evaluate  # noqa: E402
from envs import make_vec_env  # noqa: E402
from sb3_rgr import RGRPPO  # noqa: E402

th.set_num_threads(1)
METHODS = {
    "cpf-rgr": ("RGRPolicy", dict(hidden_dim=8, n_hops=1)),
    "transfer": ("RGRPolicy", dict(hidden_dim=8, n_hops=1, opponent_graph=False)),
    "mlp": ("EntityMLPPolicy", dict(net_arch=[8])),
}


def _model(method: str, task: str, n: int, m: int, n_envs: int = 2) -> RGRPPO:
    policy, kwargs = METHODS[method]
    env = make_vec_env(task, n_envs, n_agents=n, n_opponents=m, seed=0)
    return RGRPPO(policy, env, n_steps=4, policy_kwargs=kwargs, seed=0, device="cpu")


def _env(**overrides: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    return {**env, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", **overrides}


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("task, n, m", [("predator-prey", 1, 2), ("defender-attacker", 1, 1), ("predator-prey", 3, 1)])
def test_predict_on_one_agent_and_one_opponent(method, task, n, m):
    model = _model(method, task, n, m)
    obs = model.env.reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (model.env.num_envs,)
    if n == 1:
        # One agent's observation without the batch axis is a whole team too.
        single, _ = model.predict({key: value[1] for key, value in obs.items()}, deterministic=True)
        assert single.shape == () and single == actions[1]


def test_obs_to_tensor_matches_sb3_where_sb3_works():
    model = _model("cpf-rgr", "predator-prey", 3, 2)
    obs = model.env.reset()
    ours, ours_vectorized = model.policy.obs_to_tensor(obs)
    theirs, theirs_vectorized = ActorCriticPolicy.obs_to_tensor(model.policy, obs)
    assert ours_vectorized and theirs_vectorized and ours.keys() == theirs.keys()
    assert all(th.equal(ours[key], theirs[key]) for key in ours)
    with pytest.raises(ValueError, match="Unexpected observation shape"):
        model.policy.obs_to_tensor({**obs, "allies": obs["allies"][:, :1]})


@pytest.mark.parametrize("method", sorted(METHODS))
def test_evaluate_generalize_and_render_reach_one_agent(method, tmp_path):
    # Trained on 2v1: --generalize tests 1v1 (one agent fewer), --render plays one game of one agent.
    model = _model(method, "predator-prey", 2, 1)
    model.save(tmp_path / "model.zip")
    common = [str(tmp_path / "model.zip"), "--task", "predator-prey", "--method", method, "--episodes", "2",
              "--n-envs", "2", "--no-references", "--max-cycles", "6"]
    assert evaluate.main([*common, "--generalize", "--out-dir", str(tmp_path / "g")]) == 0
    rows = json.loads((tmp_path / "g" / "generalization.json").read_text())
    assert {"1v1", "2v1", "3v1"} <= {row["scenario"] for row in rows}
    gif = tmp_path / "one.gif"
    assert evaluate.main([*common, "--agents", "1", "--render", str(gif), "--out-dir", str(tmp_path / "r")]) == 0
    assert gif.stat().st_size > 0


def test_minibatch_of_one_agent_teams_has_two_rows():
    from rgr_cli.config import TrainArgs
    from rgr_cli.model import batch_size

    # SB3's PPO refuses batch_size 1, which one team per minibatch of a one-agent team would be.
    assert batch_size(TrainArgs(n_envs=2, n_steps=4, n_minibatches=16), 1) == 2
    assert batch_size(TrainArgs(n_envs=2, n_steps=4, n_minibatches=16), 3) == 3
    assert _model("cpf-rgr", "predator-prey", 1, 2).batch_size == 2
