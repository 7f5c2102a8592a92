"""Checkpoint manager, non-finite guards, statistics, tables, budgets and the progress CSV (in-process)."""

from __future__ import annotations

import json
import math
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th

# The scripts' package lives beside train.py at the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rgr_cli.checkpoints import CheckpointError, CheckpointManager, read_trainer_state
from rgr_cli.config import Scenario, TrainArgs, parse_scenarios, validate_train
from rgr_cli.errors import CLIError
from rgr_cli.guards import NonFiniteError, check_losses, check_step
from rgr_cli.rollout import episode_targets, greedy_policy, run_episodes
from rgr_cli.runlog import ProgressCSV, read_progress_csv
from rgr_cli.stats import mean_ci, summarize, t_quantile, wilson
from rgr_cli.tables import generalization_table, results_table, write_results
from rgr_cli.trainer import stage_budgets

th.set_num_threads(1)

TINY = TrainArgs(n_envs=2, n_steps=4, hidden_dim=8, n_hops=1, n_minibatches=1)


@pytest.fixture(scope="module")
def model():
    from rgr_cli.model import build_model, make_env

    scenario = Scenario(2, 1)
    env = make_env("predator-prey", scenario, TINY.n_envs, seed=0, max_cycles=10)
    return build_model(TINY, env, scenario, seed=0, device="cpu")


def _state(steps: int, stage: int = 0) -> dict:
    return {"stage": stage, "steps": steps, "scenario": "2v1", "task": "predator-prey"}


def test_save_is_loadable_and_prunes(tmp_path, model):
    manager = CheckpointManager(tmp_path, keep=2, warn=pytest.fail)
    paths = [manager.save(model, _state(steps)) for steps in (8, 16, 24)]
    assert [c.steps for c in manager.list()] == [16, 24]
    assert not paths[0].exists()
    path, state = manager.latest()
    assert path == paths[-1] and state["steps"] == 24 and state["format"] == 1
    assert not list(tmp_path.glob(".*tmp*")), "temporary files must not survive a save"
    from sb3_rgr import RGRPPO

    loaded = RGRPPO.load(path, device="cpu")
    for (k, a), b in zip(model.policy.state_dict().items(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(a, b), k
    assert loaded.policy.optimizer.state_dict()["param_groups"][0]["lr"] == TINY.learning_rate


def test_stale_temporary_of_a_killed_writer_is_removed(tmp_path, model):
    manager = CheckpointManager(tmp_path, warn=pytest.fail)
    manager.save(model, _state(8))
    stale = tmp_path / ".ckpt_s00_000000000016.zip.tmp-999999999"
    stale.write_bytes(b"half a checkpoint")
    assert manager.latest()[1]["steps"] == 8 and not stale.exists()


def test_truncated_newest_falls_back_to_previous(tmp_path, model):
    messages = []
    manager = CheckpointManager(tmp_path, keep=3, warn=messages.append)
    good = manager.save(model, _state(8))
    bad = manager.save(model, _state(16))
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    path, state = manager.latest()
    assert path == good and state["steps"] == 8
    assert any(str(bad) in m for m in messages) and any("older checkpoint" in m for m in messages)


def test_flipped_byte_is_caught_by_crc(tmp_path, model):
    path = CheckpointManager(tmp_path).save(model, _state(8))
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("policy.pth")
        offset = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.compress_size // 2
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=str(path)):
        read_trainer_state(path)


def test_all_broken_is_a_clear_error(tmp_path, model):
    manager = CheckpointManager(tmp_path, warn=lambda m: None)
    path = manager.save(model, _state(8))
    path.write_bytes(b"not a zip")
    with pytest.raises(CheckpointError, match="no loadable checkpoint") as info:
        manager.latest()
    assert str(path) in str(info.value)


def test_non_finite_model_is_never_written(tmp_path, model):
    manager = CheckpointManager(tmp_path)
    param = next(model.policy.parameters())
    saved = param.detach().clone()
    try:
        with th.no_grad():
            param.view(-1)[0] = float("nan")
        with pytest.raises(NonFiniteError, match="non-finite"):
            manager.save(model, _state(8))
    finally:
        with th.no_grad():
            param.copy_(saved)
    assert manager.list() == [] and not any(tmp_path.iterdir())


def test_guards_name_the_culprit():
    obs = {"self": np.zeros((2, 4)), "opponents": np.array([[[np.inf, 0, 0, 0]]] * 2)}
    with pytest.raises(NonFiniteError, match="observation.opponents"):
        check_step(obs, np.zeros(2), "at step 3")
    with pytest.raises(NonFiniteError, match=r"reward \(rows \[1\]\)"):
        check_step({"self": np.zeros((2, 4))}, np.array([0.0, np.nan]), "at step 3")
    with pytest.raises(NonFiniteError, match="train/value_loss"):
        check_losses({"train/value_loss": float("nan"), "train/loss": 1.0, "rollout/x": float("nan")}, "now")
    check_losses({"train/loss": 1.0, "rollout/x": float("nan")}, "now")


def test_t_quantiles_and_wilson_match_tables():
    for df, expected in [(1, 12.706), (2, 4.303), (4, 2.776), (10, 2.228), (30, 2.042), (1000, 1.962)]:
        assert t_quantile(df) == pytest.approx(expected, abs=2e-3)
    p, low, high = wilson(962, 1000)
    assert (p, round(low, 4), round(high, 4)) == (0.962, 0.9483, 0.9722)
    assert wilson(0, 10)[1] == 0.0 and wilson(10, 10)[2] == 1.0
    mean, half = mean_ci([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and half == pytest.approx(t_quantile(3) * np.std([1, 2, 3, 4], ddof=1) / 2)
    assert math.isnan(mean_ci([5.0])[1])


def test_tables_follow_the_paper_layout(tmp_path):
    rows = [
        summarize("CPF-RGR", "cpf-rgr", "predator-prey", "5v2", [7.0, 8.0], [30, 31], [True, False], "5v2"),
        summarize("TRANSFER", "transfer", "predator-prey", "5v2", [5.0, 6.0], [40, 41], [True, True], "5v2"),
        summarize("CPF-RGR", "cpf-rgr", "predator-prey", "5v3", [6.0, 6.0], [33, 35], [False, False], "5v2"),
    ]
    table = results_table(rows)
    lines = table.splitlines()
    assert "Mean Reward (MR)" in lines[0] and "Success Rate" in lines[0] and "Episode Length (EL)" in lines[0]
    assert lines[2].startswith("| N^a=5, N^o=2") and "CPF-RGR" in lines[2] and "50.0 [" in lines[2]
    assert lines[3].startswith("|  ") and "TRANSFER" in lines[3] and "100.0 [" in lines[3]
    general = generalization_table(rows).splitlines()
    assert "CPF-RGR (trained 5v2) SR %" in general[0] and "TRANSFER (trained 5v2) SR %" in general[0]
    assert general[2].startswith("| 5 vs. 2") and general[3].startswith("| 5 vs. 3")
    paths = write_results(rows, tmp_path, table)
    assert json.loads(paths["json"].read_text())[1]["sr"] == 100.0
    assert paths["csv"].read_text().splitlines()[0].startswith("policy,method,task,scenario,episodes,mr")


def test_budgets_are_exact_and_arguments_checked():
    assert sum(stage_budgets(TrainArgs(total_timesteps=3000, n_envs=8, curriculum="2v1,3v2,4v2"))) == 3000
    assert stage_budgets(TrainArgs(total_timesteps=3000, n_envs=8, curriculum="2v1,3v2,4v2")) == [1000, 1000, 1000]
    assert stage_budgets(TrainArgs(total_timesteps=None, updates_per_stage=3, n_envs=4, n_steps=5,
                                   curriculum="2v1,3v2")) == [60, 60]
    with pytest.raises(CLIError, match="multiple of --n-envs"):
        validate_train(TrainArgs(total_timesteps=1001, n_envs=8))
    with pytest.raises(CLIError, match="--agents must be >= 1"):
        validate_train(TrainArgs(agents=0))
    with pytest.raises(CLIError, match="AGENTSvOPPONENTS"):
        parse_scenarios("5v2,seven")
    assert parse_scenarios("5v2, 7 vs 3") == [Scenario(5, 2), Scenario(7, 3)]


def test_progress_csv_drops_rows_after_the_resume_point(tmp_path):
    path = tmp_path / "progress.csv"
    writer = ProgressCSV(path, resume_step=0)
    for step in (10, 20, 30):
        writer.write({"rollout/success_rate": step / 100}, {}, step)
    writer.close()
    writer = ProgressCSV(path, resume_step=21)  # the checkpoint was at 20
    writer.write({"rollout/success_rate": 0.9}, {}, 40)
    writer.close()
    columns = read_progress_csv(path)
    assert columns["env_steps"] == [10, 20, 40] and columns["rollout/success_rate"] == [0.1, 0.2, 0.9]


def test_exact_episode_count_over_parallel_games():
    from rgr_cli.model import make_env

    assert episode_targets(10, 4).tolist() == [2, 2, 3, 3]
    env = make_env("predator-prey", Scenario(3, 1), 4, seed=1, max_cycles=12)
    result = run_episodes(env, greedy_policy("predator-prey"), 10, n_agents=3)
    assert len(result.returns) == len(result.lengths) == len(result.successes) == 10
    assert (result.lengths >= 1).all() and (result.lengths <= 12).all()
