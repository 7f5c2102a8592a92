"""ONNX export of a policy for any team size, and the player that runs it without torch."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th

import envs
from sb3_rgr import RGRPPO, recipes
from sb3_rgr.export import export_onnx
from sb3_rgr.onnx_player import OnnxPolicy

ROOT = Path(__file__).resolve().parents[1]
SIZES = [(5, 2), (20, 6), (1, 1), (3, 5)]


def _predict_and_onnx_agree(model, path: Path, task: str, sizes, steps: int = 12, frame: dict | None = None) -> None:
    policy = OnnxPolicy(path)
    for n, m in sizes:
        venv = envs.make_vec_env(task, 6, n_agents=n, n_opponents=m, seed=n + m, monitor=False, **(frame or {}))
        sized = RGRPPO.load_for_env(_saved(model, path), venv, n_steps=1, batch_size=max(venv.num_envs, 2),
                                    device="cpu")
        obs = venv.reset()
        for _ in range(steps):
            expected, _ = sized.predict(obs, deterministic=True)
            np.testing.assert_array_equal(policy(obs), expected, err_msg=f"{task} {n}v{m}")
            obs, *_ = venv.step(expected)


def _saved(model, path: Path) -> Path:
    zipped = path.with_suffix(".zip")
    if not zipped.exists():
        model.save(zipped)
    return zipped


@pytest.mark.parametrize("method, frame", [("cpf-rgr", "world"), ("transfer", "world"), ("mlp", "world"),
                                           ("cpf-rgr", "local")])
def test_the_graph_acts_as_predict_at_every_size(tmp_path, method, frame):
    th.manual_seed(0)
    settings = dataclasses.replace(recipes.tuned("predator-prey"), frame=frame, hidden_dim=16, n_envs=4)
    recipe = recipes.get("predator-prey", method, 5, 2, **{f.name: getattr(settings, f.name)
                                                          for f in dataclasses.fields(settings)})
    venv = envs.make_vec_env("predator-prey", **recipe.env_kwargs, seed=0)
    model = RGRPPO(recipe.policy, venv, **recipe.model_kwargs, seed=0, device="cpu")
    path = export_onnx(model, tmp_path / "policy.onnx")
    _predict_and_onnx_agree(model, path, "predator-prey", SIZES, frame=recipes.env_options(settings))


def test_the_distance_prior_exports_exactly(tmp_path):
    th.manual_seed(0)
    settings = dataclasses.replace(recipes.tuned("predator-prey"), hidden_dim=16, n_envs=4)
    recipe = recipes.get("predator-prey", "cpf-rgr", 5, 2, **{f.name: getattr(settings, f.name)
                                                              for f in dataclasses.fields(settings)})
    venv = envs.make_vec_env("predator-prey", **recipe.env_kwargs, seed=0)
    kwargs = recipe.model_kwargs
    kwargs["policy_kwargs"] = {**kwargs["policy_kwargs"], "distance_prior": 2.0}
    model = RGRPPO(recipe.policy, venv, **kwargs, seed=0, device="cpu")
    assert model.policy.pi_features_extractor.agent_graph.distance_weight is not None
    path = export_onnx(model, tmp_path / "policy.onnx")
    _predict_and_onnx_agree(model, path, "predator-prey", SIZES[:3])


def test_a_shipped_lstm_policy_exports_exactly(tmp_path):
    source = ROOT / "models" / "defender-attacker_cpf-rgr_3v5.zip"
    model = RGRPPO.load(source, device="cpu")
    path = export_onnx(model, tmp_path / "da.onnx")
    _predict_and_onnx_agree(model, path, "defender-attacker", [(3, 5), (1, 1), (7, 10)], steps=8)


@pytest.mark.slow
def test_the_player_runs_without_torch(tmp_path):
    model = RGRPPO.load(ROOT / "models" / "predator-prey_cpf-rgr_5v2.zip", device="cpu")
    path = export_onnx(model, tmp_path / "pp.onnx", metadata={"task": "predator-prey", "plays_team": "true",
                                                              "env_options": json.dumps({})})
    code = ("import sys; from sb3_rgr.onnx_player import OnnxPolicy, play; "
            f"r = play(OnnxPolicy({str(path)!r}), 'predator-prey', 20, 6, episodes=4, n_envs=2); "
            "assert 0 <= r['sr'] <= 100 and r['latency_s'] > 0; "
            "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules, 'imported torch'; "
            "print(r['catch_rate'])")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    cli = subprocess.run([sys.executable, "-m", "sb3_rgr.onnx_player", str(path), "--scenario", "3v1", "--episodes",
                          "4"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and "predator-prey 3v1, 4 episodes: SR" in cli.stdout, cli.stderr


def test_evaluate_exports_and_tests_an_onnx_file(run_main, tmp_path):
    import evaluate as script

    onnx_file = tmp_path / "pp.onnx"
    status, err = run_main(script.main, [str(ROOT / "models" / "predator-prey_cpf-rgr_5v2.zip"), "--episodes", "0",
                                         "--export-onnx", str(onnx_file)])
    assert status == 0, err
    meta = OnnxPolicy(onnx_file).metadata
    assert meta["task"] == "predator-prey" and meta["method"] == "cpf-rgr" and meta["trained_on"] == "5v2"
    out = tmp_path / "eval"
    status, err = run_main(script.main, [str(onnx_file), str(ROOT / "models" / "predator-prey_cpf-rgr_5v2.zip"),
                                         "--episodes", "20", "--n-envs", "10", "--no-references", "--out-dir",
                                         str(out)])
    assert status == 0, err
    rows = json.loads((out / "results.json").read_text())
    onnx_row, torch_row = rows
    assert onnx_row["policy"] == "CPF-RGR (ONNX)" and onnx_row["sr"] == torch_row["sr"]
    assert onnx_row["catch_rate"] == torch_row["catch_rate"] and onnx_row["el"] == torch_row["el"]
