"""train.py as a user runs it: subprocesses with tiny budgets (plus one in-process non-finite check)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import uuid
import zipfile
from pathlib import Path

import pytest
import torch as th

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rgr_cli.config import TrainArgs  # noqa: E402
from sb3_rgr import layout  # noqa: E402

th.set_num_threads(1)

TINY = ["--n-envs", "4", "--n-steps", "8", "--hidden-dim", "16", "--n-hops", "1", "--n-minibatches", "2",
        "--max-cycles", "20", "--eval-episodes", "0", "--workers", "1"]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update({"WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", **extra})
    return env


def train(*args: str, timeout: float = 240, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, env=_env(**env), capture_output=True,
                          text=True, timeout=timeout)


def trainer_state(path: Path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("rgr_trainer.json"))


def model_data(path: Path) -> dict:
    from stable_baselines3.common.save_util import load_from_zip_file

    data, params, _ = load_from_zip_file(path, device="cpu")
    return {"data": data, "policy": params["policy"]}


def widened_to(target: Path, source: Path) -> dict:
    """The policy of the model file ``source`` widened to the slots of ``target``'s (a later curriculum stage, whose
    MLP critic may see more entities: ``TeamPolicy.widen_state_dict``)."""
    from sb3_rgr import RGRPPO
    from sb3_rgr.transfer import saved_policy_kwargs

    policy = RGRPPO.load(target, device="cpu").policy
    return policy.widen_state_dict(model_data(source)["policy"], saved_policy_kwargs(source))


def test_help_lists_every_option_in_groups_within_150_lines():
    result = train("--help", COLUMNS="100")
    assert result.returncode == 0, result.stderr
    for f in dataclasses.fields(TrainArgs):
        assert f"--{f.name.replace('_', '-')}" in result.stdout, f.name
    groups = [line.split("─ ")[1].split(" ─")[0] for line in result.stdout.splitlines() if line.startswith("╭─ ")]
    assert groups == ["options", "run options", "task-and-team options", "PPO options", "model options",
                      "curriculum options", "logging options"]
    assert len(result.stdout.splitlines()) <= 150


def test_the_option_groups_flatten_into_train_args():
    from rgr_cli.config import GROUPS, TrainCommand, train_defaults

    names = [f.name for group in GROUPS.values() for f in dataclasses.fields(group)]
    assert sorted(names) == sorted(f.name for f in dataclasses.fields(TrainArgs)) and len(set(names)) == len(names)
    args = dataclasses.replace(train_defaults("defender-attacker"), learning_rate=3e-4, curriculum="2v3,3v5")
    assert TrainCommand.of(args).flat() == args


@pytest.mark.parametrize("args, reason", [
    (["--task", "tag"], "invalid choice 'tag' for argument '--task'"),
    (["--agents", "0"], "--agents must be >= 1, got 0"),
    (["--total-timesteps", "-64"], "--total-timesteps must be > 0, got -64"),
    (["--total-timesteps", "100", "--n-envs", "8"], "must be a multiple of --n-envs"),
    (["--curriculum", "5v2,big"], "write it as AGENTSvOPPONENTS"),
    (["--method", "gnn"], "invalid choice 'gnn' for argument '--method'"),
    (["--reward", "shared"], "invalid choice 'shared' for argument '--reward'"),
    (["--clock"], "Unrecognized options: --clock"),
    (["--critic-view", "all"], "Unrecognized options: --critic-view"),
    (["--share-extractor"], "Unrecognized options: --share-extractor"),
    (["--lr-decay-from", "1"], "--lr-decay-from must be in [0, 1), got 1.0"),
    (["--critic", "gnn"], "invalid choice 'gnn' for argument '--critic'"),
    (["--nearest-opponents", "0"], "--nearest-opponents must be >= 1 or None, got 0"),
    (["--nearest-allies", "-1"], "--nearest-allies must be >= 0 or None, got -1"),
    (["--n-hops", "0"], "--n-hops must be >= 1, got 0"),
    (["--observe", "nearest", "--nearest-allies", "0"], "--observe nearest sends the entities the locality keeps"),
    (["--observe", "nearest", "--nearest-allies", "None", "--nearest-opponents", "None"], "a limit on either"),
])
def test_bad_values_exit_with_one_line(run_main, args, reason):
    import train as script

    status, err = run_main(script.main, args)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error: ") and reason in lines[0], err


@pytest.mark.slow
def test_a_bad_value_is_one_line_from_a_fresh_process():
    result = train("--agents", "0")
    assert result.returncode == 2 and result.stderr.strip() == "error: --agents must be >= 1, got 0", result.stderr
    assert "Traceback" not in result.stdout


@pytest.mark.slow
def test_linear_lr_schedule_and_mlp_critic_through_train_py(tmp_path):
    from sb3_rgr import RGRPPO

    run = tmp_path / "run"
    result = train(*TINY, "--total-timesteps", "96", "--lr-schedule", "linear", "--lr-decay-from", "0.5",
                   "--learning-rate", "0.003", "--critic", "mlp", "--run-dir", str(run))
    assert result.returncode == 0, result.stderr
    model = RGRPPO.load(run / "model.zip", device="cpu")
    # Three updates of 32 env steps: the last one started at 2/3 of the stage, a third of the way into a decay
    # that starts at 1/2, so it ran at (1 - 2/3) / (1 - 1/2) = 2/3 of the rate.
    assert abs(model.policy.optimizer.param_groups[0]["lr"] - 0.002) < 1e-9
    assert model.policy.critic_features == "mlp"
    from rgr_cli.runlog import read_progress_csv

    columns = read_progress_csv(run / "progress.csv")
    for key in ("train/approx_kl", "train/clip_fraction", "train/explained_variance", "train/policy_gradient_loss"):
        assert len(columns[key]) == 3 and all(v == v for v in columns[key]), key


@pytest.mark.slow
def test_critic_shared_trains_one_extractor_for_policy_and_value(tmp_path):
    from sb3_rgr import RGRPPO

    run = tmp_path / "run"
    result = train(*TINY, "--total-timesteps", "32", "--critic", "shared", "--run-dir", str(run))
    assert result.returncode == 0, result.stderr
    policy = RGRPPO.load(run / "model.zip", device="cpu").policy
    assert policy.share_features_extractor and policy.critic_features == "graph"
    assert policy.vf_features_extractor is policy.pi_features_extractor
    assert json.loads((run / "config.json").read_text())["args"]["critic"] == "shared"


def test_import_does_not_pull_in_wandb():
    code = "import sys, train, evaluate; assert 'wandb' not in sys.modules and 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, env=_env(), timeout=60)


@pytest.mark.slow
def test_curriculum_stage_two_starts_from_stage_one_weights(tmp_path):
    run = tmp_path / "cur"
    result = train("--curriculum", "2v1,3v2", "--total-timesteps", "64", "--learning-rate", "1e-4",
                   "--run-dir", str(run), "--seed", "3", *TINY)
    assert result.returncode == 0, result.stderr
    assert f"stage 2/2 3v2: initialised from {run / 'stages' / 'stage1_2v1.zip'}" in result.stdout
    # The critic's slots grew from 2v1's 1 + 1 to 3v2's 2 + 2; stage 2 started from the widened stage-1 weights.
    stage1 = widened_to(run / "model.zip", run / "stages" / "stage1_2v1.zip")
    final = model_data(run / "model.zip")
    stage2 = final["policy"]
    assert final["data"]["observation_space"]["allies"].shape == (2, layout.ENTITY_DIM)  # built for 3 agents
    assert final["data"]["num_timesteps"] == 32 * 3 and trainer_state(run / "model.zip")["steps"] == 64
    from rgr_cli.config import Scenario
    from rgr_cli.model import build_model, make_env

    args = TrainArgs(curriculum="2v1,3v2", n_envs=4, n_steps=8, hidden_dim=16, n_hops=1, n_minibatches=2)
    fresh = build_model(args, make_env("predator-prey", Scenario(3, 2), 4, 0, 20), Scenario(3, 2), 1003,
                        "cpu", stage=1).policy.state_dict()
    # Four updates of lr 1e-4 Adam move no weight by more than ~2e-3; a fresh init differs by far more.
    moved = max((stage2[k] - stage1[k]).abs().max().item() for k in stage1)
    apart = max((stage2[k] - fresh[k]).abs().max().item() for k in stage1)
    assert 0 < moved < 0.01 < apart


def _wait_for(predicate, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, f"trainer ended before it could be killed:\n{proc.communicate()[1]}"
        assert time.monotonic() < deadline, "no checkpoint appeared in time"
        time.sleep(0.05)


@pytest.mark.slow
def test_sigkill_then_resume_reaches_the_exact_target(tmp_path):
    run = tmp_path / "killed"
    total = 1000  # 31 rollouts of 32 env steps, then one of 8
    cmd = [sys.executable, "train.py", "--total-timesteps", str(total), "--run-dir", str(run),
           "--checkpoint-every", "2", *TINY]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: len(list((run / "checkpoints").glob("ckpt_*.zip"))) >= 2, proc, 120)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
    killed_at = max(trainer_state(p)["steps"] for p in (run / "checkpoints").glob("ckpt_*.zip"))
    assert 0 < killed_at < total
    result = train("--run-dir", str(run), "--resume")
    assert result.returncode == 0, result.stderr
    assert "resumed 5v2 from" in result.stdout
    state = trainer_state(run / "model.zip")
    assert state["steps"] == total and state["stage_done"]
    assert model_data(run / "model.zip")["data"]["num_timesteps"] == total * 5
    from rgr_cli.runlog import read_progress_csv

    steps = read_progress_csv(run / "progress.csv")["env_steps"]
    assert steps == sorted(set(steps)) and steps[-1] == total, "each env step is logged once"
    assert all(b - a == 32 for a, b in zip(steps[:-1], steps[1:-1], strict=False)) and steps[-1] - steps[-2] == 8


@pytest.mark.slow
def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    run = tmp_path / "corrupt"
    assert train("--total-timesteps", "64", "--run-dir", str(run), "--keep-checkpoints", "1", *TINY).returncode == 0
    (checkpoint,) = (run / "checkpoints").glob("ckpt_*.zip")
    checkpoint.write_bytes(checkpoint.read_bytes()[:1000])
    result = train("--run-dir", str(run), "--resume")
    assert result.returncode == 2
    assert str(checkpoint) in result.stderr and "unusable" in result.stderr and "Traceback" not in result.stderr
    again = train("--total-timesteps", "64", "--run-dir", str(run), *TINY)
    assert again.returncode == 2 and "pass --resume" in again.stderr


def _processes_with(marker: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker.encode() in (entry / "environ").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.mark.slow
def test_track_offline_writes_a_run_and_leaves_no_process(tmp_path):
    run = tmp_path / "tracked"
    marker = f"RGR_TEST_{uuid.uuid4().hex}"
    result = train("--total-timesteps", "64", "--run-dir", str(run), "--track", "--gif-every", "1", *TINY,
                   WANDB_MODE="offline", RGR_TEST_MARKER=marker)
    assert result.returncode == 0, result.stderr
    assert "W&B: offline" in result.stdout
    (offline,) = (run / "wandb").glob("offline-run-*")
    assert list(offline.glob("run-*.wandb")) and (run / "wandb_id.txt").read_text() in offline.name
    assert list((run / "media").glob("update*.gif"))
    assert list(offline.glob("files/media/videos/media/episode_*.gif")), "the GIFs go to W&B as media/episode"
    time.sleep(0.5)
    assert _processes_with(marker) == [], "a W&B service process outlived train.py"


def test_non_finite_observation_stops_training(tmp_path, monkeypatch):
    import numpy as np
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from rgr_cli import trainer as trainer_module
    from rgr_cli.guards import NonFiniteError

    class PoisonAfter(VecEnvWrapper):
        def __init__(self, venv, steps):
            super().__init__(venv)
            self.left = steps

        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            self.left -= 1
            if self.left <= 0:
                obs["opponents"][0, 0, 0] = np.nan
            return obs, rewards, dones, infos

    real = trainer_module.make_env
    monkeypatch.setattr(trainer_module, "make_env", lambda *a, **k: PoisonAfter(real(*a, **k), 20))
    args = TrainArgs(total_timesteps=256, n_envs=4, n_steps=8, hidden_dim=16, n_hops=1, n_minibatches=2,
                     checkpoint_every=1, eval_episodes=0, progress=False, device="cpu")
    run = tmp_path / "nan"
    trainer = trainer_module.Trainer(args, run, "nan")
    with pytest.raises(NonFiniteError, match=r"non-finite observation\.opponents from the environment at 76 env"):
        trainer.run()
    assert sorted(trainer_state(p)["steps"] for p in (run / "checkpoints").glob("*.zip")) == [32, 64]


def test_wandb_goes_offline_without_a_login(tmp_path, monkeypatch):
    from rgr_cli import tracking

    for key in ("WANDB_MODE", "WANDB_API_KEY", "WANDB_BASE_URL"):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("NETRC", str(tmp_path / ".netrc"))
    assert tracking.choose_mode()[0] == "offline"
    (tmp_path / ".netrc").write_text("machine api.wandb.ai login user password secret\n")
    (tmp_path / ".netrc").chmod(0o600)
    monkeypatch.setattr(tracking, "reachable", lambda host, timeout=3.0: False)
    mode, why = tracking.choose_mode()
    assert mode == "offline" and "unreachable" in why
    monkeypatch.setattr(tracking, "reachable", lambda host, timeout=3.0: True)
    assert tracking.choose_mode()[0] == "online"
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert tracking.choose_mode()[0] == "disabled"


def test_preset_sets_defaults_and_options_override_it():
    from rgr_cli.parsing import parse_train

    args = parse_train(["--preset", "paper-predator-prey", "--updates-per-stage", "2"]).args
    assert (args.curriculum, args.n_envs, args.n_steps, args.n_minibatches) == ("5v2,7v3,10v4,15v5,20v6", 128, 128, 32)
    assert (args.total_timesteps, args.updates_per_stage, args.learning_rate) == (None, 2, 1e-4)
    assert parse_train(["--preset", "paper-defender-attacker"]).args.curriculum == "2v3,3v5,5v8,7v10,10v15"


def test_resume_keeps_the_saved_run_and_refuses_structural_changes(tmp_path):
    from rgr_cli import runs
    from rgr_cli.errors import CLIError
    from rgr_cli.parsing import parse_train

    saved = TrainArgs(task="defender-attacker", agents=3, opponents=5, total_timesteps=640, n_envs=8)
    runs.save_config(tmp_path, saved, "da-run")
    invocation = parse_train(["--run-dir", str(tmp_path), "--resume", "--checkpoint-every", "3"])
    assert invocation.resume and invocation.name == "da-run" and invocation.run_dir == tmp_path
    args = invocation.args
    assert (args.task, args.agents, args.checkpoint_every) == ("defender-attacker", 3, 3)
    with pytest.raises(CLIError, match="--agents cannot change on --resume"):
        parse_train(["--run-dir", str(tmp_path), "--resume", "--agents", "4"])


def test_recorded_configs_translate_to_the_options_of_this_version(tmp_path):
    """A config.json of an earlier version: share_extractor becomes --critic shared, an option that no longer exists
    is dropped at its old default and refused in one line at any other value."""
    from rgr_cli import runs
    from rgr_cli.errors import CLIError

    removed = {"clock": False, "shaping_gamma": None, "critic_view": "policy"}
    cases = [
        ({"share_extractor": False, "critic": "mlp", **removed}, "mlp"),
        ({"share_extractor": True, "critic": "mlp", **removed}, "shared"),
        ({"share_extractor": False, "critic": "graph", **removed, "critic_view": "all"}, "graph"),  # no MLP critic
        ({"critic": "transfer", **removed, "shaping_gamma": 0.95, "gamma": 0.95}, "transfer"),  # the learner's gamma
    ]
    for n, (saved, critic) in enumerate(cases):
        run = tmp_path / str(n)
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"run_name": "r", "args": {"seed": 3, **saved}}))
        args, _ = runs.load_config(run)
        assert (args.critic, args.seed) == (critic, 3)
        assert not {"share_extractor", *removed} & set(dataclasses.asdict(args))
    for name, value in (("clock", True), ("shaping_gamma", 0.9), ("critic_view", "all")):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"run_name": "r", "args": {**removed, name: value}}))
        with pytest.raises(CLIError, match=f"--{name.replace('_', '-')} {value!r}, an option this version no") as err:
            runs.load_config(run)
        assert "\n" not in str(err.value) and str(run / "config.json") in str(err.value)


def test_the_archived_study_trials_and_shipped_models_read_as_this_version(tmp_path):
    """Every config.json of results/paper_presets and every rgr_trainer.json in models/ reads as this version's
    options."""
    from rgr_cli import runs
    from rgr_cli.config import args_from_record

    configs = sorted((ROOT / "results" / "paper_presets").glob("*/config.json"))
    assert configs
    for path in configs:
        args = runs.load_config(path.parent)[0]
        assert args.critic == "mlp" and args.preset in ("none", "cpu-predator-prey", "cpu-defender-attacker")
    models = sorted((ROOT / "models").glob("*.zip"))
    assert len(models) == 17
    for path in models:
        assert args_from_record(trainer_state(path)["args"]).critic == "mlp"


