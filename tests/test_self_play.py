"""Opponent pools drawn per game, the pool syntax of --opponent-policy, self-play's phases, a killed tiny self-play
run resumed to its exact budget, and cross-play's tables."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import envs
from envs import SCRIPTED, OpponentPool

ROOT = Path(__file__).resolve().parents[1]


def test_a_pool_draws_a_member_per_game_and_calls_each_with_whole_games():
    calls = []

    def member(value):
        def play(obs):
            calls.append((value, obs["self"].shape[0]))
            return np.full(obs["self"].shape[0], value)
        return play

    pool = OpponentPool([None, member(1), member(2)], [0.2, 0.4, 0.4], seed=3)
    pool.reset_games(np.arange(50), 50)
    assignment = pool.assignment.copy()
    assert set(assignment.tolist()) == {0, 1, 2}
    obs = {"self": np.zeros((50 * 2, 4))}
    moves = pool(obs).reshape(50, 2)
    expected = np.array([SCRIPTED, 1, 2])[assignment]
    assert (moves == expected[:, None]).all()
    assert sorted(calls) == sorted((v, 2 * int((assignment == v).sum())) for v in (1, 2))
    pool.reset_games(np.array([0, 1, 2, 3, 4, 5, 6, 7]), 50)  # only these games draw again
    assert (pool.assignment[8:] == assignment[8:]).all()
    with pytest.raises(ValueError, match="sum to 1"):
        OpponentPool([None, member(1)], [0.5, 0.6])
    with pytest.raises(RuntimeError, match="reset_games"):
        OpponentPool([None], [1.0])(obs)


@pytest.mark.parametrize("task", ["predator-prey", "defender-attacker"])
def test_a_scripted_member_plays_the_scripted_rule_in_its_games(task):
    """Games whose pool member is the scripted rule move exactly as with no opponent policy; the others as the
    member says."""
    spec = envs.get_task(task)
    E, T = 8, 15
    still = lambda obs: np.zeros(obs["self"].shape[0], dtype=np.int64)  # noqa: E731
    for learner in spec.sides:
        team_learns = learner == spec.sides[0]
        pool = OpponentPool([None, still], [0.5, 0.5], seed=1)
        mixed = envs.make_vec_env(task, E, seed=5, learner=learner, opponent_policy=pool, monitor=False)
        scripted = envs.make_vec_env(task, E, seed=5, learner=learner, monitor=False)
        frozen = envs.make_vec_env(task, E, seed=5, learner=learner, opponent_policy=still, monitor=False)
        for venv in (mixed, scripted, frozen):
            venv.reset()
        rng = np.random.default_rng(0)
        by_member = pool.assignment.copy()
        for _ in range(T):
            moves = rng.integers(5, size=mixed.num_envs)
            for venv in (mixed, scripted, frozen):
                venv.unwrapped.step_games(moves.reshape(E, -1))
        pos = {name: (v.unwrapped.task.opp_pos if team_learns else v.unwrapped.task.agent_pos)
               for name, v in (("mixed", mixed), ("scripted", scripted), ("frozen", frozen))}
        rule, member = by_member == 0, by_member == 1
        assert rule.any() and member.any()
        assert np.array_equal(pos["mixed"][rule], pos["scripted"][rule]), learner
        assert np.array_equal(pos["mixed"][member], pos["frozen"][member]), learner


def test_the_pool_syntax_of_opponent_policy():
    from rgr_cli.config import parse_opponent_pool
    from rgr_cli.errors import CLIError

    assert parse_opponent_pool("a.zip") == [("a.zip", 1.0)]
    assert parse_opponent_pool("scripted=0.25,a.zip,b.zip") == [(None, 0.25), ("a.zip", 0.375), ("b.zip", 0.375)]
    assert parse_opponent_pool("a.zip=0.5,scripted=0.5") == [("a.zip", 0.5), (None, 0.5)]
    for bad, reason in (("a.zip=0.7,b.zip=0.7", "sum to 1"), ("a.zip=x", "must be a number"),
                        ("a.zip=0.5", "sum to 1"), ("=0.5", "MODEL=SHARE")):
        with pytest.raises(CLIError, match=reason):
            parse_opponent_pool(bad)


def test_self_play_phases_alternate_sides_against_growing_pools(tmp_path):
    from rgr_cli.config import train_defaults
    from rgr_cli.selfplay import phase_budget, phases
    from sb3_rgr import recipes

    args = train_defaults("predator-prey")
    plan = phases(args, tmp_path)
    G = recipes.SELF_PLAY.generations
    assert [p.side for p in plan] == ["predators", "prey"] * G
    assert all(p.args.total_timesteps == phase_budget(args) for p in plan)
    assert phase_budget(args) * G <= args.total_timesteps and phase_budget(args) % args.n_envs == 0
    assert plan[0].args.opponent_policy == "scripted" and plan[0].args.init_from is None
    prey_1 = plan[1].args
    assert prey_1.learn == "prey" and prey_1.nearest_allies is None  # the prey's own defaults
    share = recipes.SELF_PLAY.scripted_share
    assert prey_1.opponent_policy == f"scripted={share:g},{tmp_path}/phases/g0_predators/model.zip"
    last = plan[-1].args
    assert last.init_from == f"{tmp_path}/phases/g{G - 2}_prey/model.zip"
    assert last.opponent_policy.count("_predators/model.zip") == G


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update({"WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    return env


def _steps(model: Path) -> int:
    with zipfile.ZipFile(model) as archive:
        return json.loads(archive.read("rgr_trainer.json"))["steps"]


@pytest.mark.slow
def test_a_killed_tiny_self_play_run_resumes_to_the_exact_budget_of_every_phase(tmp_path):
    run = tmp_path / "sp"
    cmd = [sys.executable, "train.py", "--self-play", "--total-timesteps", "256", "--n-envs", "4", "--n-steps", "8",
           "--hidden-dim", "16", "--n-hops", "1", "--n-minibatches", "2", "--max-cycles", "20", "--workers", "1",
           "--checkpoint-every", "1", "--eval-episodes", "20", "--eval-envs", "10", "--no-progress",
           "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    third = run / "phases" / "g1_predators" / "checkpoints"
    try:
        deadline = time.monotonic() + 180
        while not (third.is_dir() and any(third.glob("ckpt_*.zip"))):
            assert proc.poll() is None, f"self-play ended before it could be killed:\n{proc.communicate()[1]}"
            assert time.monotonic() < deadline, "the third phase never wrote a checkpoint"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
    assert not (run / "phases" / "g1_predators" / "model.zip").exists()
    result = subprocess.run([sys.executable, "train.py", "--run-dir", str(run), "--resume"], cwd=ROOT, env=_env(),
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    assert "resumed 5v2 from" in result.stdout and "generation 1: the predators" not in result.stdout
    phases = sorted((run / "phases").iterdir())
    assert [p.name for p in phases] == [f"g{g}_{s}" for g in range(4) for s in ("predators", "prey")]
    assert all(_steps(p / "model.zip") == 64 for p in phases)
    cells = json.loads((run / "eval" / "cross_play.json").read_text())
    assert {(c["team"], c["opponent"]) for c in cells} == {
        (t, o) for t in ("Greedy (scripted)", "self-play predators") for o in ("Scripted rule", "self-play prey")}
    assert all(c["episodes"] == 20 and 0 <= c["catch_rate"] <= 100 for c in cells)
    assert (run / "eval" / "cross_play.png").stat().st_size > 0

    # evaluate.py on the same files: the prey alone beside their side's references, then a cross-play.
    sys.path.insert(0, str(ROOT))
    import evaluate

    prey, out = str(run / "phases" / "g3_prey"), tmp_path / "eval"
    assert evaluate.main([prey, "--episodes", "10", "--n-envs", "5", "--out-dir", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["policy"] for r in rows] == ["CPF-RGR", "Scripted rule", "Random"]
    shipped = str(ROOT / "models" / "predator-prey_mlp_5v2.zip")
    assert evaluate.main([prey, "--opponent-policy", shipped, "--episodes", "10", "--n-envs", "5", "--out-dir",
                          str(out), "--no-references"]) == 0
    assert "against" in (out / "results.md").read_text()
    assert evaluate.main([shipped, prey, "--cross-play", "--episodes", "10", "--n-envs", "5", "--out-dir",
                          str(out)]) == 0
    cells = json.loads((out / "cross_play.json").read_text())
    assert len(cells) == 4 and {c["team"] for c in cells} == {"Greedy (scripted)", "mlp predator-prey_mlp_5v2.zip"}


def _cells():
    from rgr_cli.crossplay import Cell
    from rgr_cli.stats import summarize

    episodes = dict(returns=[1.0, 2.0, 0.5], lengths=[10, 20, 50], successes=[True, True, False], caught=[2, 2, 1],
                    opponents=[2, 2, 2], capture_steps=[15, 30, 9], timeouts=[False, False, True])
    return [Cell(t, o, summarize(t, "greedy", "predator-prey", "5v2", **episodes))
            for t in ("A", "B") for o in ("x", "y")]


def test_cross_play_tables_give_each_figure_apart():
    from rgr_cli.crossplay import cross_play_tables

    text = cross_play_tables(_cells(), "title")
    assert text.count("| team \\ opponents | x") == 3  # SR, catch rate, time to capture
    # 5 of 6 prey caught over 3 episodes: the mean of 100, 100 and 50 (a resample of three 50s has odds 1 in 27, above
    # the 2.5 % tail, so the bootstrap interval reaches down to 50); 54 steps over 5 captures.
    assert "83.3 [50.0, 100.0]" in text and "| 10.8" in text


@pytest.mark.slow
def test_the_cross_play_heat_map_and_table_go_to_wandb(tmp_path, monkeypatch):
    from rgr_cli.crossplay import cell_records, plot_cross_play
    from rgr_cli.tracking import Tracker

    monkeypatch.setenv("WANDB_MODE", "offline")
    figure = plot_cross_play(_cells(), tmp_path / "cross_play.png")
    tracker = Tracker(tmp_path, "cross-play", {}, ["predator-prey"], "sb3-rgr", None, resume=False)
    try:
        tracker.log_cross_play(figure, cell_records(_cells()))
    finally:
        tracker.finish()
    (offline,) = (tmp_path / "wandb").glob("offline-run-*")
    assert list(offline.glob("files/media/images/media/cross_play_*.png"))
    assert list(offline.glob("files/media/table/eval/cross_play_*.table.json"))
