"""sweep.py as a user runs it: a tiny grid on a local Ray with 2 CPUs, the same grid killed and resumed, a tiny
search, and bad inputs refused in one line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray.tune", reason="the sweep extra is not installed")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rgr_cli.checkpoints import read_trainer_state  # noqa: E402

# 12 updates of 8 games x 16 steps per trial, a checkpoint every 3 updates, a short evaluation.
BUDGET = 12 * 8 * 16
TINY = ["--", "--total-timesteps", str(BUDGET), "--n-envs", "8", "--n-steps", "16", "--hidden-dim", "16",
        "--n-minibatches", "2", "--max-cycles", "20", "--eval-episodes", "20", "--eval-envs", "10",
        "--checkpoint-every", "3"]
# --search samples the hidden size and the minibatches itself.
TINY_SEARCH = [a for i, a in enumerate(TINY) if a not in ("--hidden-dim", "--n-minibatches")
               and TINY[i - 1] not in ("--hidden-dim", "--n-minibatches")]
GRID = ["--methods", "mlp", "--seeds", "0", "1", "--cpus", "2", "--report-every", "1"]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update({"WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    return env


def sweep(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "sweep.py", *args], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


def trial_dirs(folder: Path) -> list[Path]:
    return sorted(d for d in folder.iterdir() if d.is_dir() and d.name.startswith("predator-prey__"))


def check_exact_budgets(folder: Path) -> None:
    dirs = trial_dirs(folder)
    assert [d.name for d in dirs] == ["predator-prey__mlp__5v2__0", "predator-prey__mlp__5v2__1"]
    for d in dirs:
        assert read_trainer_state(d / "model.zip")["steps"] == BUDGET
        steps = [int(line.split(",")[0]) for line in (d / "progress.csv").read_text().splitlines()[1:]]
        assert steps == list(range(128, BUDGET + 1, 128)), f"{d.name}: {steps}"


def check_aggregate(folder: Path) -> None:
    rows = json.loads((folder / "results.json").read_text())
    assert [(r["method"], r["seed"]) for r in rows] == [("mlp", 0), ("mlp", 1), ("mlp", "mean"), ("greedy", "-"),
                                                        ("random", "-")]
    mean = rows[2]
    assert mean["n_seeds"] == 2 and mean["sr"] == pytest.approx((rows[0]["sr"] + rows[1]["sr"]) / 2)
    assert all(r["episodes"] == 20 for r in rows if r["seed"] != "mean")
    header = (folder / "results.csv").read_text().splitlines()[0]
    assert header.startswith("task,scenario,method,label,seed")
    text = (folder / "results.md").read_text()
    assert "mean of 2" in text and "Greedy (scripted)" in text and "Wall time of the sweep" in text
    assert (folder / "sr_curves.png").stat().st_size > 1000


def test_tiny_grid_runs_two_trials_at_a_time_and_aggregates(tmp_path):
    done = sweep(*GRID, "--root", str(tmp_path), "--name", "grid", *TINY)
    assert done.returncode == 0, done.stderr[-3000:]
    folder = tmp_path / "grid"
    check_exact_budgets(folder)
    check_aggregate(folder)
    assert "2 trials on Ray (2 CPUs, 1 per trial)" in done.stdout
    assert "MLP 5v2 seed 1" in done.stdout and f"{BUDGET:,}/{BUDGET:,} env steps" in done.stdout
    # Both trials were running at once at some moment of the live view.
    tables = done.stdout.split(" sweep: 2 trials")
    assert any(t.count("running") == 2 for t in tables), done.stdout
    # A finished sweep resumed does nothing but rebuild its table.
    again = sweep("--root", str(tmp_path), "--name", "grid", "--resume")
    assert again.returncode == 0, again.stderr[-3000:]
    check_exact_budgets(folder)


def test_sigkill_mid_sweep_then_resume_ends_every_trial_on_its_budget(tmp_path):
    folder = tmp_path / "killed"
    log = open(tmp_path / "first.log", "w")  # noqa: SIM115 - closed below
    # Its own session, so the kill takes the driver and every Ray process it started, as a crash of the machine would.
    proc = subprocess.Popen([sys.executable, "sweep.py", *GRID, "--root", str(tmp_path), "--name", "killed",
                             *TINY[:2], str(BUDGET * 4), *TINY[3:]], cwd=ROOT, env=_env(), stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        if folder.is_dir() and all(list(d.glob("checkpoints/*.zip")) for d in trial_dirs(folder)) \
                and len(trial_dirs(folder)) == 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    log.close()
    assert not (folder / "results.json").exists()
    unfinished = [d for d in trial_dirs(folder) if not (d / "model.zip").exists()]
    assert unfinished, "the sweep finished before it was killed; the test needs a longer budget"

    done = sweep("--root", str(tmp_path), "--name", "killed", "--resume")
    assert done.returncode == 0, done.stderr[-3000:]
    for d in trial_dirs(folder):
        assert read_trainer_state(d / "model.zip")["steps"] == BUDGET * 4
        steps = [int(line.split(",")[0]) for line in (d / "progress.csv").read_text().splitlines()[1:]]
        assert steps == list(range(128, BUDGET * 4 + 1, 128)), f"{d.name}: {steps}"
    assert any("resumed 5v2" in (folder / f"{d.name}.log").read_text() for d in unfinished)
    rows = json.loads((folder / "results.json").read_text())
    assert [(r["method"], r["seed"]) for r in rows][:3] == [("mlp", 0), ("mlp", 1), ("mlp", "mean")]


def test_search_ends_with_a_train_command_line(tmp_path):
    done = sweep("--search", "--methods", "mlp", "--seeds", "0", "--num-samples", "2", "--cpus", "2",
                 "--root", str(tmp_path), "--name", "search", *TINY_SEARCH)
    assert done.returncode == 0, done.stderr[-3000:]
    line = done.stdout.split("best configuration (test SR ")[1].splitlines()[1].strip()
    assert line.startswith("python train.py ") and "--learning-rate" in line and "--ent-coef" in line
    assert "--method mlp" in line and "--seed 0" in line and "--agents 5 --opponents 2" in line
    trials = [d for d in (tmp_path / "search" / "predator-prey__mlp__5v2__0").iterdir() if d.is_dir()]
    assert len(trials) == 2


@pytest.mark.parametrize("args, reason", [
    (["--methods", "ppo"], "ppo"),
    (["--methods"], "methods"),
    (["--seeds"], "seeds"),
    (["--scenarios", "0v2"], "at least 1 agent"),
    (["--scenarios", "5v2", "--curriculum", "5v2,7v3"], "not both"),
    (["--address", "127.0.0.1:9"], "cannot reach the Ray cluster at 127.0.0.1:9"),
    (["--address", "not an address"], "is not auto, HOST:PORT or ray://HOST:PORT"),
    (["--", "--seed", "3"], "--seed is set by the sweep"),
    (["--", "--learning-rate", "-1"], "--learning-rate must be > 0"),
    (["--search", "--seeds", "0", "1"], "one method on one scenario and seed"),
    (["--resume"], "--resume needs the --name"),
    (["--name", "nothing-here", "--resume"], "is not a sweep folder"),
])
def test_bad_input_is_one_error_line(tmp_path, args, reason):
    done = sweep("--root", str(tmp_path), *args, timeout=60)
    assert done.returncode == 2, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and reason in lines[0], done.stderr
    assert not any(tmp_path.iterdir()), "a refused sweep must leave no folder behind"


def test_without_ray_the_error_says_how_to_install_it(monkeypatch):
    from rgr_cli.errors import CLIError
    from rgr_cli.sweep import runner

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(CLIError, match=r'pip install -e "\.\[sweep\]"'):
        runner.require_ray()


def test_help_documents_every_option():
    done = sweep("--help", timeout=60)
    assert done.returncode == 0
    for option in ("--methods", "--seeds", "--scenarios", "--curriculum", "--address", "--cpus-per-trial",
                   "--gpus-per-trial", "--resume", "--search", "--num-samples", "--grace-steps", "--report-every"):
        assert option in done.stdout


def test_smallest_study_writes_every_table_with_every_column_filled(tmp_path):
    results = tmp_path / "RESULTS.md"
    done = sweep("--study", "smoke", "--seeds", "0", "--cpus", "2", "--root", str(tmp_path), "--name", "study",
                 "--study-steps", "256", "--results", str(results), "--", "--n-envs", "8", "--n-steps", "16",
                 "--hidden-dim", "16", "--n-minibatches", "2", "--max-cycles", "20", "--eval-episodes", "20",
                 "--eval-envs", "10", timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    text = results.read_text()
    for heading in ("## Table I: predator-prey", "## Table III: predator-prey", "## Ablations: predator-prey 3v1",
                    "## Learning curves", "## Reading"):
        assert heading in text
    assert "python sweep.py --study smoke" in text and "Total wall time" in text
    # The setting is read from the trials' configs, not written in the report's code.
    assert "hidden size 16, 8 games x 16 steps per update, 4 epochs of 2 minibatches, lr 0.001 for the first 50% " \
        "of each stage, then linearly down to 0" in text
    assert "predator-prey trains on the per-agent credit" in text
    sections = {block.split("\n", 1)[0]: block for block in text.split("## ")[1:]}

    def table_rows(block: str) -> list[list[str]]:
        lines = [line for line in block.splitlines() if line.startswith("|")][2:]
        return [[c.strip() for c in line.strip("|").split("|")] for line in lines]

    table_one = table_rows(sections["Table I: predator-prey"])
    means = [r for r in table_one if r[2].startswith("**mean of")]
    assert [r[1] for r in means] == ["CPF-RGR", "TRANSFER", "MLP"]
    assert all(cell for r in means for cell in r[1:]), means
    assert {r[1] for r in table_one if r[2] == "-"} == {"Greedy (scripted)", "Random"}
    table_three = table_rows(next(v for k, v in sections.items() if k.startswith("Table III")))
    assert [r[0] for r in table_three] == ["3v1 (trained)", "3v2", "3v3", "2v1", "4v1"]
    assert all(cell and cell != "-" for r in table_three for cell in r), table_three
    ablations = table_rows(next(v for k, v in sections.items() if k.startswith("Ablations")))
    assert len(ablations) == 6 and all(r[1] not in ("", "-") and r[2] not in ("", "-") for r in ablations)
    assert (tmp_path / "RESULTS_predator-prey_curves.png").stat().st_size > 1000
    # Every cell comes from a run folder with its config: 3 methods + 4 ablations, one seed.
    configs = sorted((tmp_path / "study").glob("*/config.json"))
    assert len(configs) == 7


def test_study_report_names_the_learning_rate_schedule():
    from rgr_cli.sweep.study_report import _lr_words

    assert _lr_words({"learning_rate": 1e-3}) == "lr 0.001"  # configs written before the schedule existed
    assert _lr_words({"learning_rate": 1e-3, "lr_schedule": "linear", "lr_decay_from": 0.0}) == \
        "lr 0.001, linearly down to 0"
    assert _lr_words({"learning_rate": 1e-3, "lr_schedule": "linear", "lr_decay_from": 0.5}) == \
        "lr 0.001 for the first 50% of each stage, then linearly down to 0"
