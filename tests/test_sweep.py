"""sweep.py as a user runs it: a tiny grid on a local Ray with 2 CPUs, killed mid-sweep and resumed, a tiny
search, and bad inputs refused in one line."""

from __future__ import annotations

import json
import lzma
import os
import re
import shutil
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
from rgr_cli.sweep.config import parse_sweep  # noqa: E402
from studies.paper import STUDIES  # noqa: E402


def parse(argv: list[str]):
    """sweep.py's parse of ``argv``, with the studies sweep.py hands in."""
    return parse_sweep(argv, studies=tuple(STUDIES))


def study_points(args, train_argv, root: Path):
    return STUDIES[args.study].points(args, train_argv, root)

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


def check_exact_budgets(folder: Path, budget: int = BUDGET) -> None:
    dirs = trial_dirs(folder)
    assert [d.name for d in dirs] == ["predator-prey__mlp__5v2__0", "predator-prey__mlp__5v2__1"]
    for d in dirs:
        assert read_trainer_state(d / "model.zip")["steps"] == budget
        steps = [int(line.split(",")[0]) for line in (d / "progress.csv").read_text().splitlines()[1:]]
        assert steps == list(range(128, budget + 1, 128)), f"{d.name}: {steps}"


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


@pytest.mark.slow
def test_a_tiny_grid_killed_mid_sweep_resumes_two_trials_at_a_time_to_their_budgets_and_aggregates(tmp_path):
    folder = tmp_path / "killed"
    budget = BUDGET * 4
    log_path = tmp_path / "first.log"
    log = open(log_path, "w")  # noqa: SIM115 - closed below
    # start_new_session: the kill takes the driver and every Ray process it started, as a crash of the machine would.
    proc = subprocess.Popen([sys.executable, "sweep.py", *GRID, "--root", str(tmp_path), "--name", "killed",
                             *TINY[:2], str(budget), *TINY[3:]], cwd=ROOT, env=_env(), stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        if folder.is_dir() and all(list(d.glob("checkpoints/*.zip")) for d in trial_dirs(folder)) \
                and len(trial_dirs(folder)) == 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, log_path.read_text()[-3000:]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    log.close()
    first = log_path.read_text()
    assert "2 trials on Ray (2 CPUs, 1 per trial)" in first
    # Both trials were running at once at some moment of the live view.
    assert any(t.count("running") == 2 for t in first.split(" sweep: 2 trials")), first[-3000:]
    assert not (folder / "results.json").exists()
    unfinished = [d for d in trial_dirs(folder) if not (d / "model.zip").exists()]
    assert unfinished, "the sweep finished before it was killed; the test needs a longer budget"
    # The killed process's wall time was saved as it went (every --report-every second).
    killed_wall = float((folder / "wall_s.txt").read_text())
    assert killed_wall > 0

    done = sweep("--root", str(tmp_path), "--name", "killed", "--resume")
    assert done.returncode == 0, done.stderr[-3000:]
    assert float((folder / "wall_s.txt").read_text()) > killed_wall
    check_exact_budgets(folder, budget)
    check_aggregate(folder)
    assert "MLP 5v2 seed 1" in done.stdout and f"{budget:,}/{budget:,} env steps" in done.stdout
    assert any("resumed 5v2" in (folder / f"{d.name}.log").read_text() for d in unfinished)
    # A finished sweep resumed does nothing but rebuild its table.
    again = sweep("--root", str(tmp_path), "--name", "killed", "--resume")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "all 2 trials have finished" in again.stdout
    check_exact_budgets(folder, budget)


def test_wall_clock_adds_this_process_to_the_earlier_ones_and_saves_as_it_goes(tmp_path, monkeypatch):
    from rgr_cli.sweep import runner

    now = [100.0]
    monkeypatch.setattr(runner.time, "monotonic", lambda: now[0])
    (tmp_path / "wall_s.txt").write_text("50.0\n")
    archive = tmp_path / "archive"
    archive.mkdir()
    clock = runner.WallClock(tmp_path, archive)
    assert clock.earlier == 50.0
    now[0] = 130.0
    assert clock.save() == 80.0
    assert float((tmp_path / "wall_s.txt").read_text()) == float((archive / "wall_s.txt").read_text()) == 80.0
    # A new process starts from what the killed one saved.
    assert runner.WallClock(tmp_path).earlier == 80.0


def test_wall_clock_ticks_while_its_block_runs(tmp_path):
    from rgr_cli.sweep import runner

    clock = runner.WallClock(tmp_path)
    with clock.ticking(0.2):
        deadline = time.monotonic() + 10
        while not (tmp_path / "wall_s.txt").is_file() and time.monotonic() < deadline:
            time.sleep(0.01)
    assert float((tmp_path / "wall_s.txt").read_text()) >= 0.2


@pytest.mark.slow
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
    (["--address", "not an address"], "is not auto, HOST:PORT or ray://HOST:PORT"),
    (["--", "--seed", "3"], "--seed is set by the sweep"),
    (["--", "--learning-rate", "-1"], "--learning-rate must be > 0"),
    (["--search", "--seeds", "0", "1"], "one method on one scenario and seed"),
    (["--resume"], "--resume needs the --name"),
    (["--name", "nothing-here", "--resume"], "is not a sweep folder"),
    (["--study", "paper", "--", "--stage-steps", "6400"], "a study fixes its curricula and budgets"),
    (["--study", "paper", "--", "--preset", "cpu-predator-prey"], "a study fixes its curricula and budgets"),
    (["--report-only"], "add --resume"),
])
def test_bad_input_is_one_error_line(run_main, tmp_path, args, reason):
    import sweep as script

    status, err = run_main(script.main, ["--root", str(tmp_path), *args])
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error: ") and reason in lines[0], err
    assert not any(tmp_path.iterdir()), "a refused sweep must leave no folder behind"


@pytest.mark.slow
def test_an_unreachable_cluster_is_one_error_line_from_a_fresh_process(tmp_path):
    done = sweep("--root", str(tmp_path), "--address", "127.0.0.1:9", timeout=60)
    assert done.returncode == 2, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: cannot reach the Ray cluster at 127.0.0.1:9"), done.stderr
    assert not any(tmp_path.iterdir()), "a refused sweep must leave no folder behind"


def test_without_ray_the_error_says_how_to_install_it(monkeypatch):
    from rgr_cli.errors import CLIError
    from rgr_cli.sweep import runner

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(CLIError, match=r'pip install -e "\.\[sweep\]"'):
        runner.require_ray()


@pytest.mark.slow
def test_help_documents_every_option():
    done = sweep("--help", timeout=60)
    assert done.returncode == 0
    for option in ("--methods", "--seeds", "--scenarios", "--curriculum", "--address", "--cpus-per-trial",
                   "--gpus-per-trial", "--resume", "--search", "--num-samples", "--grace-steps", "--report-every"):
        assert option in done.stdout


SMOKE_TRAIN = ["--", "--n-envs", "8", "--n-steps", "16", "--hidden-dim", "16", "--n-minibatches", "2",
               "--max-cycles", "20", "--eval-episodes", "20", "--eval-envs", "10"]


def _sections(text: str) -> dict[str, str]:
    return {block.split("\n", 1)[0]: block for block in text.split("## ")[1:]}


def _table_rows(block: str) -> list[list[str]]:
    lines = [line for line in block.splitlines() if line.startswith("|")][2:]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def _section(sections: dict[str, str], prefix: str) -> list[list[str]]:
    return _table_rows(next(v for k, v in sections.items() if k.startswith(prefix)))


SMOKE_TRIALS = ["predator-prey__cpf-rgr__3v1-3v2-4v2__0", "predator-prey__cpf-rgr__paper-LSTM__3v1__0",
                "predator-prey__mlp__3v1-3v2-4v2__0", "predator-prey__transfer__3v1-3v2-4v2__0"]


def check_archive(archive: Path, folder: Path) -> None:
    """Every finished trial's small files are in the archive, the same bytes as in its run folder; no model."""
    assert sorted(d.name for d in archive.iterdir() if d.is_dir()) == SMOKE_TRIALS
    assert not list(archive.rglob("*.zip")) and not list(archive.rglob("tb")) and not list(archive.rglob("*.log"))
    assert {"sweep.json", "wall_s.txt", "references.json"} <= {p.name for p in archive.iterdir()}
    for name in SMOKE_TRIALS:
        run, kept = folder / name, archive / name
        assert sorted(p.name for p in (kept / "eval").iterdir()) == sorted(p.name for p in (run / "eval").iterdir())
        for path in ("config.json", *(f"eval/{p.name}" for p in (run / "eval").iterdir())):
            assert (kept / path).read_bytes() == (run / path).read_bytes(), path
        assert lzma.decompress((kept / "progress.csv.xz").read_bytes()) == (run / "progress.csv").read_bytes()
        assert json.loads((kept / "trainer_state.json").read_text()) == read_trainer_state(run / "model.zip")
        assert sum(p.stat().st_size for p in kept.rglob("*") if p.is_file()) < 100_000


def check_glance(archive: Path, folder: Path, readme: Path) -> None:
    """The README's results table, from the archive alone: between its marker lines, one row per Table I size with
    the aggregate's mean of every method, then the zero-shot row; the text around the markers is left alone."""
    from studies.paper.glance import BEGIN, END, main

    readme.write_text(f"# Title\n\nabove\n\n{BEGIN}\nold table\n{END}\n\nbelow\n")
    assert main(["--archive", str(archive), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith(f"# Title\n\nabove\n\n{BEGIN}\n") and text.endswith(f"{END}\n\nbelow\n")
    assert "old table" not in text
    rows = _table_rows(text)
    assert [r[:2] for r in rows] == [["predator-prey", "3v1"], ["", "4v2"],
                                     ["predator-prey, zero-shot: the 3v1 default run", "4v2"]]
    aggregate = json.loads((folder / "results.json").read_text())
    for method, column in (("cpf-rgr", 2), ("transfer", 3), ("mlp", 4)):
        # The curriculum trials' own evaluation is the last stage's size (4v2): the aggregate's mean of the seeds.
        mean = next(r for r in aggregate if r["method"] == method and r["seed"] == "mean" and not r["label"].count(","))
        assert rows[1][column].startswith(f"{mean['sr']:.1f}"), (method, rows[1])
    assert all(cell != "pending" for r in rows for cell in r)
    # Main's second run rewrites the same block.
    main(["--archive", str(archive), "--readme", str(readme)])
    assert readme.read_text() == text


def _tables(folder: Path, results: Path) -> tuple[str, dict[str, str], list[list[str]]]:
    """The aggregate's rows, RESULTS.md's sections but the wall time (its sum grows with every sweep process), and
    the per-trial wall-time table."""
    sections = _sections(results.read_text())
    wall = sections.pop(next(k for k in sections if k.startswith("Wall time")))
    return (folder / "results.json").read_text(), sections, _table_rows(wall)


@pytest.mark.slow
def test_smoke_study_trains_a_three_stage_curriculum_evaluates_and_reports_pending_trials(tmp_path):
    results = tmp_path / "RESULTS.md"
    archive = tmp_path / "archive"
    command = ("--study", "smoke", "--seeds", "0", "--cpus", "2", "--root", str(tmp_path), "--name", "study",
               "--results", str(results), "--archive", str(archive), *SMOKE_TRAIN)
    done = sweep(*command, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    folder = tmp_path / "study"
    # Every stage of the tiny curriculum on its own --stage-steps budget, every evaluation written once.
    run = folder / "predator-prey__cpf-rgr__3v1-3v2-4v2__0"
    assert sorted(p.name for p in (run / "stages").iterdir()) == ["stage1_3v1.zip", "stage2_3v2.zip", "stage3_4v2.zip"]
    assert [h["env_steps"] for h in read_trainer_state(run / "model.zip")["history"]] == [512, 256, 256]
    for name in ("results", "zero_shot", "final", "unseen", "generalize"):
        assert (run / "eval" / f"{name}.json").is_file(), name
    assert {r["scenario"] for r in json.loads((run / "eval" / "zero_shot.json").read_text())} == {"3v1", "4v2"}
    # Every cell comes from a run folder with its config: 3 methods + the smoke study's one ablation, one seed.
    assert len(sorted(folder.glob("*/config.json"))) == 4

    text = results.read_text()
    sections = _sections(text)
    for heading in ("Table I: predator-prey", "Zero-shot: predator-prey, the 3v1 models",
                    "One policy for every size: predator-prey", "Table III: predator-prey",
                    "Ablations: predator-prey 3v1", "Wall time", "Learning curves", "Reading"):
        assert any(k.startswith(heading) for k in sections), heading
    assert "python sweep.py --study smoke" in text and "4 of 4 trials finished" in text
    assert "pending" not in text
    # The setting is read from the trials' configs, not written in the report's code.
    assert "hidden size 16, 8 games x 16 steps per update, 4 epochs of 2 minibatches, lr 0.001 for the first 50% " \
        "of each stage, then linearly down to 0" in text
    assert "predator-prey trains 3v1 (512) -> 3v2 (256) -> 4v2 (256) env steps" in text
    table_one = _section(sections, "Table I")
    means = [r for r in table_one if r[2].startswith("**mean of")]
    assert [r[1] for r in means] == ["CPF-RGR", "TRANSFER", "MLP"] * 2
    assert [r[0] for r in table_one if r[0]] == ["3v1 (trained)", "4v2 (trained)"]
    assert {r[1] for r in table_one if r[2] == "-"} == {"Greedy (scripted)", "Random"}
    zero_shot = _section(sections, "Zero-shot")
    assert [r[0] for r in zero_shot] == ["CPF-RGR", "TRANSFER", "MLP", "CPF-RGR, paper LSTM", "Greedy (scripted)",
                                         "Random"]
    assert all(cell and cell != "pending" for r in zero_shot for cell in r), zero_shot
    header = [line for line in sections[next(k for k in sections if k.startswith("One policy"))].splitlines()
              if line.startswith("|")][0]
    assert "3v1 (trained)" in header and "3v2 (trained)" in header and "5v2 (beyond)" in header
    table_three = _section(sections, "Table III")
    assert [r[0] for r in table_three if r[0]] == ["3v1 (trained)", "3v2 (trained)", "4v2 (trained)"]
    assert all(cell and cell != "pending" for r in table_three for cell in r[1:]), table_three
    ablations = _section(sections, "Ablations")
    assert [r[0] for r in ablations] == ["full CPF-RGR (the default run)",
                                         "no opponent graph (= TRANSFER, the default run)", "paper LSTM"]
    assert all(r[1] not in ("", "pending") for r in ablations)
    assert len(_section(sections, "Wall time")) == 4
    assert (tmp_path / "RESULTS_predator-prey_curves.png").stat().st_size > 1000
    assert (tmp_path / "RESULTS_predator-prey_generalization.png").stat().st_size > 1000

    # A fresh clone: runs/ is gone, the archive was committed. The same command trains nothing
    # (no model written, nothing logged by train.py) and gives the same tables.
    check_archive(archive, folder)
    check_glance(archive, folder, tmp_path / "README.md")
    first = _tables(folder, results)
    shutil.rmtree(folder)
    again = sweep(*command, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"archive {archive}: 4 finished trials restored, 0 archived" in again.stdout
    assert "all 4 trials have finished" in again.stdout and "on Ray" not in again.stdout
    assert not list(folder.rglob("*.zip")) and not list(folder.rglob("checkpoints"))
    assert not any(log.read_text() for log in folder.glob("*.log"))
    assert "4 of 4 trials finished" in results.read_text()
    assert _tables(folder, results) == first

    # A trial that has not run (nor been archived): its cells say pending, the rest renders as before, without
    # Ray; --resume on a fresh clone takes the sweep's arguments from the archive.
    shutil.rmtree(folder)
    shutil.rmtree(archive / "predator-prey__mlp__3v1-3v2-4v2__0")
    again = sweep("--root", str(tmp_path), "--name", "study", "--resume", "--report-only", "--archive", str(archive),
                  timeout=120)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "3 finished trials restored" in again.stdout
    text = results.read_text()
    assert "3 of 4 trials finished" in text
    sections = _sections(text)
    mlp_row = next(r for r in _section(sections, "Zero-shot") if r[0] == "MLP")
    assert mlp_row[1:] == ["pending", "pending"]
    assert [r[3:6] for r in _section(sections, "Table I") if r[1] == "MLP" and r[2] == "0"] == [["pending"] * 3] * 2
    assert any(r[1] == "pending" for r in _section(sections, "Wall time"))


@pytest.mark.slow
def test_paper_study_trains_every_method_and_seed_through_the_presets(tmp_path):
    import dataclasses

    from rgr_cli.config import (
        DEFAULT_SIZES,
        PRESETS,
        Scenario,
        parse_stage_steps,
        parse_stages,
        stage_label,
        train_defaults,
    )
    from rgr_cli.parsing import parse_train
    from rgr_cli.sweep.config import load_points, point_args, save_points
    from rgr_cli.trainer import stage_budgets
    from studies.paper.trials import ABLATIONS, DEFAULT_RUN, PAPER_TASKS

    args, train_argv = parse(["--study", "paper", "--root", str(tmp_path), "--name", "paper"])
    points = study_points(args, train_argv, tmp_path / "paper")
    curricula = [p for p in points if not p.variant]
    defaults = [p for p in points if p.variant == DEFAULT_RUN]
    ablations = [p for p in points if p.variant and p.variant != DEFAULT_RUN]
    assert len(points) == 51 and len(curricula) == 18 and len(defaults) == 9 and len(ablations) == 24
    tasks = ("predator-prey", "defender-attacker")
    every = sorted((t, m, s) for t in tasks for m in ("cpf-rgr", "transfer", "mlp") for s in (0, 1, 2))
    assert sorted((p.key.split("__")[0], p.method, p.seed) for p in curricula) == every
    # The default run is trained apart exactly where the preset's stage 1 is not it (defender-attacker starts on
    # 3v5 with every teammate and attacker in view): stage 1 against train.py without options, settings that only
    # shape the curriculum aside.
    later = ("preset", "curriculum", "stage_steps", "stage_learning_rates", "total_timesteps", "workers", "agents",
             "opponents")
    for spec in PAPER_TASKS:
        preset = parse_train(["--preset", spec.preset]).args
        default = parse_train(["--task", spec.task]).args
        same = (stage_budgets(preset)[0] == default.total_timesteps
                and parse_stages(preset.curriculum)[0] == (Scenario(*DEFAULT_SIZES[spec.task]),)
                and dataclasses.replace(preset, **{f: getattr(default, f) for f in later}) == default)
        assert spec.default_run_trials == (not same), spec.task
    assert sorted((p.key.split("__")[0], p.method, p.seed) for p in defaults) == [
        e for e in every if e[0] == "defender-attacker"]
    for p in defaults:
        trial = point_args(p)
        assert (p.scenario, trial.agents, trial.opponents, trial.curriculum) == ("2v3", 2, 3, "")
        assert trial.total_timesteps == train_defaults(p.key.split("__")[0]).total_timesteps
        assert [(e.name, e.scenarios) for e in p.evaluations] == [("zero_shot", "3v5,5v8,7v10")]
    for p in curricula:
        task = p.key.split("__")[0]
        preset = PRESETS[f"cpu-{task}"]
        # The preset's mixed stages need its two workers, where a sweep trial would train in one process.
        assert p.command[-4:] == ("--preset", f"cpu-{task}", "--workers", "2")
        trial = point_args(p)
        assert trial.workers == 2 and trial.stage_learning_rates == preset["stage_learning_rates"]
        # The stages and budgets are the preset's as it is now, not a copy.
        assert p.scenario == "-".join(map(stage_label, parse_stages(preset["curriculum"])))
        assert stage_budgets(trial) == parse_stage_steps(preset["stage_steps"])
        evaluations = {e.name: e for e in p.evaluations}
        assert evaluations["final"].stage == len(stage_budgets(trial))
        assert evaluations["unseen"].max_episodes == evaluations["generalize"].max_episodes == 500
        trained = {size for label in p.scenario.split("-") for size in label.split("+")}
        assert not trained & set(evaluations["unseen"].scenarios.split(","))
        # Every trained size but the last stage's own (train.py's evaluation) and every Table I size, in full.
        sizes = ("5v2,10v4,15v5,20v6" if task == "predator-prey" else "2v3,3v5,5v8,7v10").split(",")
        assert set(evaluations["final"].scenarios.split(",")) == (trained | set(sizes)) - {p.scenario.split("-")[-1]
                                                                                             .split("+")[0]}
        if task == "defender-attacker":
            assert "zero_shot" not in evaluations  # the default-run trials take it
            assert {"2v4", "5v9"} <= set(evaluations["generalize"].scenarios.split(","))
        else:
            assert evaluations["zero_shot"].stage == 1
            assert evaluations["zero_shot"].scenarios == ",".join(sizes)
            assert evaluations["zero_shot"].max_episodes is None
    for p in ablations:
        task = p.key.split("__")[0]
        trial = point_args(p)
        first = Scenario(*DEFAULT_SIZES[task])
        assert (trial.agents, trial.opponents, trial.curriculum) == (first.n_agents, first.n_opponents, "")
        # train.py's default budget: the default run's, which they compare with.
        assert trial.total_timesteps == train_defaults(task).total_timesteps
        assert dict(ABLATIONS)[p.variant] == p.command[:len(dict(ABLATIONS)[p.variant])]
        assert [e.name for e in p.evaluations] == ["zero_shot"]
        # Every ablation changes the task's default (the summary one swaps the summary the task trains with).
        fields = [flag[2:].replace("-", "_") for flag in dict(ABLATIONS)[p.variant][::2]]
        assert any(getattr(trial, f) != getattr(train_defaults(task), f) for f in fields)
    # Both tasks default to the mean summary, so both train the paper's LSTM as the summary ablation.
    common = ("no intrinsic reward", "intrinsic sign +1", "no prediction loss", "paper LSTM")
    assert {(p.key.split("__")[0], p.variant, p.seed) for p in ablations} == {
        (t, v, s) for t in tasks for v in common for s in (0, 1, 2)}

    # The trials as built are what a resumed study runs, whatever the presets say by then.
    save_points(tmp_path / "paper", points)
    assert load_points(tmp_path / "paper") == points

    # --study-steps scales every stage and every ablation down alike.
    args, train_argv = parse(["--study", "paper", "--root", str(tmp_path), "--name", "quick",
                                    "--study-steps", "3200"])
    for p in study_points(args, train_argv, tmp_path / "quick"):
        assert set(stage_budgets(point_args(p))) == {3200}


@pytest.mark.slow
def test_study_report_renders_before_any_trial_has_finished(tmp_path):
    from studies.paper.report import write_study
    from studies.paper.trials import PAPER_TASKS

    args, train_argv = parse(["--study", "paper", "--root", str(tmp_path), "--name", "paper"])
    points = study_points(args, train_argv, tmp_path / "paper")
    out = write_study(PAPER_TASKS, points, {}, tmp_path / "RESULTS.md", "python sweep.py --study paper", 0.0,
                      "this machine")
    text = out.read_text()
    assert "0 of 51 trials finished" in text and "No trial has finished yet." in text
    sections = _sections(text)
    table_one = _section(sections, "Table I: predator-prey")
    assert [r[0] for r in table_one if r[0]] == ["5v2 (trained)", "10v4 (trained)", "15v5 (trained)",
                                                 "20v6 (beyond)"]
    paper = [r[6] for r in table_one if r[1] == "CPF-RGR" and r[2] == "**mean**"]
    assert paper == ["96.2 / 30.5", "89.0 (OCR unclear) / 27.7", "99.6 / 25.1", "99.9 / 22.4"]
    assert all(r[4] == "pending" for r in table_one)
    table_three = _section(sections, "Table III: defender-attacker")
    assert ["", "5v9", "pending", "pending", "pending", "pending", "95.8 / 93.3"] in table_three
    assert len(_section(sections, "Wall time")) == 51
    # The defender-attacker zero-shot rows are the default-run trials' (the preset starts on 3v5).
    assert [r[0] for r in _section(sections, "Zero-shot: defender-attacker")][:3] == [
        "CPF-RGR, default run", "TRANSFER, default run", "MLP, default run"]
    assert [r[0] for r in _section(sections, "Zero-shot: predator-prey")][:3] == ["CPF-RGR", "TRANSFER", "MLP"]
    across = _section(sections, "One policy for every size: defender-attacker")
    assert [r for r in across if r][0][0] == "CPF-RGR"


@pytest.mark.slow
def test_study_report_takes_the_defender_attacker_zero_shot_and_ablations_from_the_default_run_trials(tmp_path):
    from rgr_cli import runs
    from studies.paper.report import write_study
    from studies.paper.trials import DEFAULT_RUN, PAPER_TASKS

    args, train_argv = parse(["--study", "paper", "--root", str(tmp_path), "--name", "paper"])
    points = [p for p in study_points(args, train_argv, tmp_path / "paper") if p.key.startswith("defender")]

    def write(point, name, scenarios, sr):
        rows = [{"task": "defender-attacker", "scenario": s, "method": point.method, "policy": point.label,
                 "episodes": 1000, "mr": 1.0, "mr_ci": 0.1, "sr": sr, "sr_low": sr - 1, "sr_high": sr + 1, "el": 30.0,
                 "el_ci": 1.0} for s in scenarios]
        folder = Path(point.run_dir) / runs.EVAL
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}.json").write_text(json.dumps(rows))

    # A curriculum trial's final model plays 2v3 at 50 %, the default run (its own trial) 90 %: the zero-shot
    # table and the ablations' reference must show the default run's, Table I the curriculum's.
    for p in points:
        if p.variant == DEFAULT_RUN:
            write(p, "results", ["2v3"], 90.0 + p.seed)
            write(p, "zero_shot", ["3v5", "5v8", "7v10"], 80.0)
        elif p.variant:
            write(p, "results", ["2v3"], 70.0)
        else:
            write(p, "results", ["3v5"], 60.0)
            write(p, "final", ["2v3", "5v8", "7v10"], 50.0)
    text = write_study(PAPER_TASKS, points, {}, tmp_path / "RESULTS.md", "python sweep.py --study paper", 0.0,
                       "this machine").read_text()
    sections = _sections(text)
    zero_shot = {r[0]: r[1:] for r in _section(sections, "Zero-shot: defender-attacker, the 2v3 models")}
    assert zero_shot["CPF-RGR, default run"][0].startswith("91.0") and "seeds 90.0 / 91.0 / 92.0" in \
        zero_shot["CPF-RGR, default run"][0]
    assert zero_shot["MLP, default run"][1].startswith("80.0")
    ablations = {r[0]: r for r in _section(sections, "Ablations: defender-attacker 2v3")}
    assert ablations["full CPF-RGR (the default run)"][1] == "90.0, 91.0, 92.0"
    assert ablations["no intrinsic reward"][4] == "-21.0"
    table_one = _section(sections, "Table I: defender-attacker")
    assert [r[4] for r in table_one if r[1] == "CPF-RGR" and r[2] == "0"][:2] == ["50.0 [49.0, 51.0]",
                                                                                "60.0 [59.0, 61.0]"]
    # 2v3 is trained (rank 1 of the mixed stage), 10v15 is not.
    assert "2v3 (trained)" in text and "10v15 (beyond)" in text
    assert "CPF-RGR's 2v3 model is at or above the MLP's on 9 of 9 (seed, size) pairs" in text


@pytest.mark.slow
def test_study_report_takes_a_trials_budgets_from_what_it_ran(tmp_path):
    """A trial names its preset; one edited after the trial ran must not rewrite that trial's budgets, and trials of
    one task that ran other budgets are named apart."""
    import dataclasses

    from rgr_cli import runs
    from rgr_cli.sweep.config import point_args
    from studies.paper.report import budget_words, setting_differences

    args, train_argv = parse(["--study", "paper", "--root", str(tmp_path), "--name", "paper"])
    points = [p for p in study_points(args, train_argv, tmp_path / "paper")
              if p.key.startswith("defender") and not p.variant]
    now = point_args(points[0])
    first, *_, last = now.stage_steps.split(",")
    assert f"3v5 ({int(first):,}) -> 3v5+2v3 ({int(last):,})" in budget_words(points[0])
    ran = dataclasses.replace(point_args(points[0]), stage_steps=f"1000000,{last}")
    Path(points[0].run_dir).mkdir(parents=True)
    runs.save_config(Path(points[0].run_dir), ran, "ran")
    assert f"3v5 (1,000,000) -> 3v5+2v3 ({int(last):,})" in budget_words(points[0])
    text = setting_differences(points)
    assert "(1,000,000)" in text and f"({int(first):,})" in text and "its trials differ" in text
    # Defender-attacker's curriculum keeps the paper's LSTM where its default run takes a mean: both are named.
    assert "defender-attacker trains on the team reward and summarises the opponents with the paper's LSTM" in text
    assert "mean" not in text
    default_run = next(p for p in study_points(args, train_argv, tmp_path / "paper")
                       if p.key.startswith("defender-attacker__cpf-rgr__default-run"))
    Path(default_run.run_dir).mkdir(parents=True)
    runs.save_config(Path(default_run.run_dir), point_args(default_run), "default run")
    text = setting_differences([*points, default_run])
    assert "LSTM, nearest first (its default run trials: a projected mean" in text


@pytest.mark.slow
def test_study_report_names_the_curriculum_trials_over_the_wall_bound(tmp_path):
    from studies.paper.numbers import PAPER
    from studies.paper.report import curriculum_wall, n_stages

    args, train_argv = parse(["--study", "paper", "--root", str(tmp_path), "--name", "paper"])
    points = study_points(args, train_argv, tmp_path / "paper")
    curricula = [p for p in points if n_stages(p) > 1][:3]
    pending = {"status": "pending", "train_s": None, "eval_s": 0.0}
    timings = {p.key: dict(pending) for p in points}
    assert curriculum_wall(points, timings) is None
    bound = PAPER.curriculum_minutes
    for p, minutes in zip(curricula, (bound - 1, bound + 13, 30.0)):
        timings[p.key] = {"status": "done", "train_s": minutes * 60 - 30, "eval_s": 30.0}
    text = curriculum_wall(points, timings)
    slow = curricula[1]
    assert text.startswith("Wall time: 2 of 3 finished curriculum trials took <= 90 min")
    assert text.endswith(f"over it: {slow.key.split('__')[0]} {slow.label} {slow.scenario} seed {slow.seed} 103 min.")


def test_the_live_view_shows_the_budget_a_trial_reports(capsys):
    """A restored sweep brings back the live view it was built with; a trial's own report of its budget wins."""
    import pickle
    from types import SimpleNamespace

    from ray import cloudpickle

    from rgr_cli.sweep.live_view import LiveView

    # Tune pickles the callbacks with the experiment: by name, so a restored sweep runs the view's current code.
    assert b"on_trial_result" not in cloudpickle.dumps(LiveView({}, {}, every_s=1.0))
    view = pickle.loads(pickle.dumps(LiveView({"k": "CPF-RGR 3v5 seed 0"}, {"k": 3_307_200}, every_s=1e9)))
    trial = SimpleNamespace(trial_id="t0", config={"point": {"key": "k"}}, status="RUNNING")
    view.on_trial_result(0, [trial], trial, {"env_steps": 4096, "budget": 4_307_200, "success": 0.5})
    view.on_trial_complete(0, [trial], trial)
    assert "4,096/4,307,200 env steps" in capsys.readouterr().out


def test_a_resumed_study_keeps_its_saved_trials_and_names_the_ones_it_would_build_today(tmp_path, capsys):
    from rgr_cli.sweep.config import save_points, save_sweep
    from rgr_cli.sweep.runner import sweep_points

    command = ["--study", "smoke", "--seeds", "0", "--root", str(tmp_path), "--name", "study", *SMOKE_TRAIN]
    root = tmp_path / "study"
    args, train_argv = parse(command)
    built = study_points(args, train_argv, root)
    save_sweep(root, args, train_argv)
    resume = ["--root", str(tmp_path), "--name", "study", "--resume"]
    # Saved before a change that added a trial: the saved ones run, the new one is named.
    save_points(root, built[1:])
    resumed = sweep_points(*parse(resume), root, STUDIES["smoke"])
    assert [p.key for p in resumed] == [p.key for p in built[1:]]
    err = capsys.readouterr().err
    assert f"keeps the {len(built) - 1} trials" in err and f"1 others ({built[0].key})" in err and "0 of them" in err
    save_points(root, built)
    sweep_points(*parse(resume), root, STUDIES["smoke"])
    assert capsys.readouterr().err == ""


@pytest.mark.slow
def test_an_archived_trial_with_other_settings_is_refused_and_nothing_is_restored(tmp_path):
    import dataclasses

    from rgr_cli import runs
    from rgr_cli.sweep.config import point_args

    archive = tmp_path / "archive"
    command = ["--study", "smoke", "--seeds", "0", "--root", str(tmp_path), "--name", "study", "--archive",
               str(archive), *SMOKE_TRAIN]
    points = {p.key: p for p in study_points(*parse(command), tmp_path / "study")}
    # The curriculum trial as a changed preset would have trained it (another epoch count, one evaluation less);
    # the transfer trial as the study trains it now but for settings only the opponent graph reads (it has none).
    unread = {"opponent_summary": "lstm", "lstm_dim": 5}
    for key, change, evaluations in (("predator-prey__cpf-rgr__3v1-3v2-4v2__0", {"n_epochs": 3}, ("unseen",)),
                                     ("predator-prey__transfer__3v1-3v2-4v2__0", unread, ())):
        kept, point = archive / key, points[key]
        (kept / "eval").mkdir(parents=True)
        runs.save_config(kept, dataclasses.replace(point_args(point), **change), key)
        (kept / "trial.json").write_text(json.dumps(
            {"evaluations": [list(e) for e in point.evaluations if e.name not in evaluations]}))
        (kept / "eval" / "results.json").write_text("[]")
        (kept / "trainer_state.json").write_text(json.dumps({"format": 1, "steps": 1024, "elapsed_s": 1.0}))
    done = sweep(*command, timeout=120)
    assert done.returncode == 2, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --archive "), done.stderr
    assert "trial predator-prey__cpf-rgr__3v1-3v2-4v2__0 was trained with other settings" in lines[0]
    assert "--n-epochs 3 (now 4)" in lines[0] and "evaluations unseen" in lines[0]
    assert "transfer" not in lines[0] and "more archived trials" not in lines[0]
    assert not (tmp_path / "study").exists(), "a refused archive must restore nothing"


@pytest.fixture(scope="module")
def committed_study():
    """The paper study's trials as sweep.py builds them now, their run folders the committed archive's."""
    from studies.paper.glance import ARCHIVE, archived_points

    return ROOT / ARCHIVE, archived_points(ROOT / ARCHIVE, STUDIES["paper"])


@pytest.mark.slow
def test_every_committed_trial_stands_for_the_paper_study_as_it_is_built_now(committed_study):
    """make reproduce on a fresh clone restores every trial from the archive instead of training it: each compares
    equal to its trial now, and the archive stores no machine's absolute path."""
    from rgr_cli.sweep.archive import archived_differences
    from rgr_cli.sweep.folders import TRAINER_STATE_FILE

    archive, points = committed_study
    assert len(points) == 51
    for p in points:
        kept = Path(p.run_dir)
        assert (kept / TRAINER_STATE_FILE).is_file(), kept.name
        assert archived_differences(p, kept, ROOT) == [], kept.name
        for name in ("config.json", TRAINER_STATE_FILE):
            recorded = json.loads((kept / name).read_text())["args"]
            assert recorded["run_dir"] == f"runs/paper_presets/{kept.name}", (kept.name, name)


@pytest.mark.slow
def test_the_readme_results_table_is_the_one_the_committed_archive_gives(committed_study):
    from studies.paper.glance import BEGIN, END, archived_references, glance_block

    archive, points = committed_study
    block = glance_block(STUDIES["paper"].tasks, points, archived_references(archive), "python -m studies.paper.glance")
    rows = _table_rows(block)
    assert len(rows) == 4 + 4 + 1
    assert all(re.fullmatch(r"\d+\.\d \[\d+\.\d, \d+\.\d\]", cell) for r in rows for cell in r[2:6])
    readme = (ROOT / "README.md").read_text()
    if BEGIN in readme:
        assert readme.split(BEGIN, 1)[1].split(END, 1)[0].strip() == block.strip(), \
            "README.md's results table is stale: run python -m studies.paper.glance"


def test_the_archive_stores_the_paths_inside_the_working_directory_relative_to_it(tmp_path):
    """A trial archived from a sweep run in the repository records its run folder and --init-from relative to it,
    and still compares equal to the same trial asked with absolute paths."""
    import dataclasses

    from rgr_cli import runs
    from rgr_cli.sweep.archive import archive_trial, archived_differences
    from rgr_cli.sweep.config import grid, point_args
    from rgr_cli.sweep.folders import TRAINER_STATE_FILE

    workdir = tmp_path / "repo"
    start = workdir / "models" / "start.zip"
    start.parent.mkdir(parents=True)
    for name in ("start.zip", "other.zip"):  # the trial's options check that the file exists; nothing loads it
        (start.parent / name).write_bytes(b"")
    args, train_argv = parse(["--methods", "mlp", "--seeds", "0", "--root", str(workdir / "runs"), "--name", "sw",
                              "--", "--init-from", str(start)])
    point = grid(args, train_argv, workdir / "runs" / "sw")[0]
    run_dir = Path(point.run_dir)
    (run_dir / "eval").mkdir(parents=True)
    trained = point_args(point)
    runs.save_config(run_dir, trained, point.key)
    (run_dir / "eval" / "results.json").write_text("[]")
    state = {"format": 1, "steps": 1024, "elapsed_s": 1.0, "args": dataclasses.asdict(trained)}
    (run_dir / TRAINER_STATE_FILE).write_text(json.dumps(state))
    archive = tmp_path / "archive"
    assert archive_trial(run_dir, (), archive, workdir)
    kept = archive / point.key
    for name in ("config.json", TRAINER_STATE_FILE):
        recorded = json.loads((kept / name).read_text())["args"]
        assert recorded["run_dir"] == f"runs/sw/{point.key}" and recorded["init_from"] == "models/start.zip"
    assert archived_differences(point, kept, workdir) == []
    # Another --init-from is still told apart.
    other = dataclasses.replace(point, argv=tuple(a.replace("start.zip", "other.zip") for a in point.argv))
    assert archived_differences(other, kept, workdir) == ["--init-from models/start.zip (now models/other.zip)"]
