"""Data-parallel PPO (``train.py --workers``): the gradient average, identical ranks, resume, failures."""

from __future__ import annotations

import io
import json
import socket
import zipfile
from pathlib import Path

import pytest
import torch as th
import torch.distributed as dist
import torch.multiprocessing as mp

from rgr_cli.errors import CLIError
from rgr_cli.parsing import parse_train
from tests.test_train_cli import TINY, model_data, train, trainer_state


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _average_rank(rank: int, world: int, port: int, inputs: th.Tensor, out: str, kind: str) -> None:
    from sb3_rgr.rgr_ppo import data_parallel
    from sb3_rgr.rgr_ppo.data_parallel import (
        GradientAverager,
        SharedMemoryAverager,
        broadcast_parameters,
        gradient_averager,
        parameters_agree,
    )

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    th.manual_seed(rank)  # different weights on every rank until the broadcast
    module = th.nn.ModuleDict({"net": th.nn.Sequential(th.nn.Linear(3, 4), th.nn.Tanh(), th.nn.Linear(4, 1)),
                               "unused": th.nn.Linear(2, 2)})  # no gradient on any rank: reduced as zeros
    broadcast_parameters(module)
    agree_before = parameters_agree(module)
    if kind == "fallback":  # rank 0 cannot create the block: every rank must take gloo, none may hang
        if rank == 0:
            def refuse(*args, **kwargs):
                raise OSError("no /dev/shm here")

            data_parallel.shared_memory.SharedMemory = refuse
        averager = gradient_averager(module)
        assert type(averager) is GradientAverager
    else:
        averager = (GradientAverager if kind == "gloo" else SharedMemoryAverager)(module)
    grads = []
    for call in range(3):  # successive calls reuse the block: its flags must keep the ranks in step
        module.zero_grad(set_to_none=True)
        module["net"](inputs[call, rank]).pow(2).mean().backward()
        averager()
        grads.append([p.grad.clone() for p in module.parameters()])
    averager.close()
    th.save({"grads": grads, "agree": agree_before, "params": module.state_dict()}, out)
    dist.destroy_process_group()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gloo", "shared", "fallback"])
def test_gradient_average_equals_the_gradient_of_the_union(tmp_path, kind):
    world, inputs = 2, th.randn(3, 2, 6, 3)
    outs = [str(tmp_path / f"rank{r}.pt") for r in range(world)]
    port = _free_port()
    procs = [mp.get_context("spawn").Process(target=_average_rank, args=(r, world, port, inputs, outs[r], kind))
             for r in range(world)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    got = [th.load(o) for o in outs]
    assert all(g["agree"] for g in got)
    for call in range(3):
        module = th.nn.ModuleDict({"net": th.nn.Sequential(th.nn.Linear(3, 4), th.nn.Tanh(), th.nn.Linear(4, 1)),
                                   "unused": th.nn.Linear(2, 2)})
        module.load_state_dict(got[0]["params"])
        module["net"](inputs[call].reshape(12, 3)).pow(2).mean().backward()  # equal shares: the mean of the means
        want = [p.grad if p.grad is not None else th.zeros_like(p) for p in module.parameters()]
        for rank in range(world):
            for g, w in zip(got[rank]["grads"][call], want, strict=True):
                assert th.allclose(g, w, atol=1e-6)
        for a, b in zip(got[0]["grads"][call], got[1]["grads"][call], strict=True):
            assert th.equal(a, b)  # bitwise: the ranks then take the same optimizer step


def _as_if_killed_after_the_first_kept_checkpoint(run: Path) -> None:
    """Leave only the oldest checkpoint a finished run kept, as if the run had been killed right after writing it."""
    import shutil

    for path in sorted((run / "checkpoints").glob("*.zip"))[1:]:
        path.unlink()
    shutil.rmtree(run / "stages")
    (run / "model.zip").unlink()


@pytest.mark.slow
def test_two_workers_train_resume_and_stay_identical(tmp_path):
    run = tmp_path / "dp"
    common = [*TINY, "--workers", "2", "--run-dir", str(run), "--checkpoint-every", "1", "--no-progress",
              "--total-timesteps", "128"]
    first = train(*common)
    assert first.returncode == 0, first.stderr
    # Every stage ends with a check that the ranks' weights agree bitwise; reaching the model means they did.
    assert trainer_state(run / "model.zip")["steps"] == 128
    assert model_data(run / "model.zip")["data"]["n_envs"] == 2 * 5  # rank 0's share: 2 of TINY's 4 games
    assert json.loads((run / "config.json").read_text())["args"]["workers"] == 2
    rows = (run / "progress.csv").read_text().splitlines()
    column = rows[0].split(",").index("env_steps")
    assert [int(r.split(",")[column]) for r in rows[1:]] == [32, 64, 96, 128]  # both ranks' games counted
    _as_if_killed_after_the_first_kept_checkpoint(run)
    resumed = train(*common, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed 5v2 from" in resumed.stdout + resumed.stderr
    assert trainer_state(run / "model.zip")["steps"] == 128
    assert trainer_state(run / "model.zip")["updates"] == 4


@pytest.mark.slow
def test_torchrun_launches_the_same_run_as_spawned_workers(tmp_path):
    import subprocess
    import sys

    common = [*TINY, "--no-progress", "--total-timesteps", "128"]
    spawned = train(*common, "--workers", "2", "--run-dir", str(tmp_path / "spawned"))
    assert spawned.returncode == 0, spawned.stderr
    root = Path(__file__).resolve().parents[1]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "train.py"]
    at = common.index("--workers")  # TINY's one worker: the launcher's two processes are the workers
    launched = subprocess.run([*torchrun, *common[:at], *common[at + 2:], "--run-dir", str(tmp_path / "launched")],
                              cwd=root, capture_output=True, text=True, timeout=240,
                              env={**_launcher_env(), "WANDB_MODE": "disabled"})
    assert launched.returncode == 0, launched.stderr
    assert "leaked" not in launched.stderr
    a = model_data(tmp_path / "spawned" / "model.zip")["policy"]
    b = model_data(tmp_path / "launched" / "model.zip")["policy"]
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)  # same seeds, same ranks: same bits
    assert json.loads((tmp_path / "launched" / "config.json").read_text())["args"]["workers"] == 2


def _launcher_env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if not k.startswith(("WANDB_", "RANK", "WORLD_SIZE", "MASTER_"))}


def test_workers_under_torchrun_are_its_processes(monkeypatch):
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", "29500")
    assert parse_train(["--n-envs", "48", "--total-timesteps", "4800"]).args.workers == 3
    with pytest.raises(CLIError, match="torchrun started 3 processes"):
        parse_train(["--workers", "2"])


def _fail(*_args) -> None:
    raise RuntimeError("rank 1 broke before joining the group")


FAILING_RUN = """
import sys
from pathlib import Path
from rgr_cli.parsing import parse_train
from rgr_cli.parallel import data_parallel
from tests.test_data_parallel import _fail
args = parse_train(["--workers", "2"]).args
with data_parallel(args, Path(sys.argv[1]), "x", None, target=_fail):
    import time
    time.sleep(60)  # rank 0 would wait here (or in the group's rendezvous) without the watchdog
"""


@pytest.mark.slow
def test_a_worker_that_fails_before_joining_ends_rank_0(tmp_path):
    import subprocess
    import sys
    import time

    start = time.monotonic()
    result = subprocess.run([sys.executable, "-c", FAILING_RUN, str(tmp_path)], capture_output=True, text=True,
                            timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert result.returncode == 1
    assert "sb3-rgr-rank1 exited with status 1" in result.stderr
    assert time.monotonic() - start < 50


@pytest.mark.slow
def test_rank_scenarios_mix_team_sizes_and_resume(tmp_path):
    run = tmp_path / "mix"
    common = [*TINY, "--agents", "2", "--opponents", "1", "--workers", "2", "--rank-scenarios", "2v1,4v2",
              "--run-dir", str(run), "--checkpoint-every", "1", "--no-progress", "--total-timesteps", "96"]
    first = train(*common)
    assert first.returncode == 0, first.stderr
    assert model_data(run / "model.zip")["data"]["n_envs"] == 2 * 2  # rank 0: 2 games of 2v1
    _as_if_killed_after_the_first_kept_checkpoint(run)
    # Rank 1 rebuilds its 4v2 model from rank 0's 2v1 checkpoint, optimizer state included; the weights must agree.
    resumed = train(*common, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert trainer_state(run / "model.zip")["updates"] == 3


@pytest.mark.slow
def test_a_mixed_curriculum_stage_trains_each_rank_on_its_size_at_its_stage_rate(tmp_path):
    """--curriculum 2v1,2v1+3v1: stage 2 starts from stage 1's weights, rank 1 plays 3v1 games, the stage's rate is
    its --stage-learning-rates entry, and the final model (rank 0's, 2v1) plays on."""
    run = tmp_path / "mixed"
    result = train(*TINY, "--curriculum", "2v1,2v1+3v1", "--workers", "2", "--stage-learning-rates", "1e-3,2e-4",
                   "--lr-schedule", "constant", "--total-timesteps", "128", "--run-dir", str(run), "--no-progress")
    assert result.returncode == 0, result.stderr
    assert "predator-prey 2v1 -> 2v1+3v1" in result.stdout
    assert f"stage 2/2 2v1+3v1: initialised from {run / 'stages' / 'stage1_2v1.zip'}" in result.stdout
    final = model_data(run / "model.zip")
    assert final["data"]["n_envs"] == 2 * 2  # rank 0: 2 games of 2v1
    assert trainer_state(run / "model.zip")["scenario"] == "2v1"
    with zipfile.ZipFile(run / "model.zip") as archive:
        optimizer = th.load(io.BytesIO(archive.read("policy.optimizer.pth")), weights_only=False)
    assert optimizer["param_groups"][0]["lr"] == pytest.approx(2e-4)


def test_stage_learning_rates_follow_the_schedule_within_each_stage():
    from rgr_cli.config import learning_rate_at

    args = parse_train(["--curriculum", "5v2,10v4", "--stage-learning-rates", "1e-3,3e-4", "--lr-decay-from",
                        "0.5", "--workers", "1"]).args
    assert learning_rate_at(args, 0.25, 0) == pytest.approx(1e-3)
    assert learning_rate_at(args, 0.25, 1) == pytest.approx(3e-4)
    assert learning_rate_at(args, 0.75, 1) == pytest.approx(1.5e-4)
    assert learning_rate_at(parse_train(["--workers", "1"]).args, 0.75) == pytest.approx(5e-4)


@pytest.mark.parametrize("argv, reason", [
    (["--curriculum", "5v2,5v2+10v4", "--workers", "1"], r"mixed stage 5v2\+10v4 needs one --workers process per"),
    (["--curriculum", "5v2,5v2+10v4+20v6", "--workers", "2"], "--workers 3, got 2"),
    (["--curriculum", "5v2+10v4", "--workers", "2", "--rank-scenarios", "5v2,10v4"], "not both"),
    (["--curriculum", "5v2,10v4", "--stage-learning-rates", "1e-3"], "gives 1 rates for 2 stages"),
    (["--curriculum", "5v2,10v4", "--stage-learning-rates", "1e-3,0"], "must be > 0"),
    (["--curriculum", "5v2,10v4", "--stage-learning-rates", "1e-3,fast"], "cannot read --stage-learning-rates"),
    (["--curriculum", "5v2,5v2+10x"], "cannot read scenario '10x'"),
    (["--workers", "2", "--rank-scenarios", "5v2"], "one per worker"),
    (["--workers", "2", "--rank-scenarios", "3v1,5v2"], "the first scenario is the run's own"),
    (["--workers", "2", "--rank-scenarios", "5v2,10v4", "--curriculum", "5v2,10v4"], "single-stage"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--workers", "3", "--n-envs", "32"], "multiple of --workers"),
    (["--workers", "2", "--device", "cuda"], "CPU"),
])
def test_bad_worker_options_are_refused(argv, reason):
    with pytest.raises(CLIError, match=reason):
        parse_train(argv)


def test_sweep_trials_train_in_one_process_unless_told():
    from rgr_cli.sweep.config import SweepArgs, _trial_defaults

    assert _trial_defaults(SweepArgs(), [])[:2] == ["--workers", "1"]
    assert "--workers" not in _trial_defaults(SweepArgs(), ["--workers", "2"])


def test_the_default_worker_count_follows_the_machine_and_the_run(monkeypatch):
    """No --workers: 2 on a CPU run with 2 usable cores and an even --n-envs, else 1."""
    from rgr_cli import config

    monkeypatch.setattr(config, "usable_cores", lambda: 2)
    assert parse_train([]).args.workers == 2
    assert parse_train(["--device", "cpu", "--task", "defender-attacker"]).args.workers == 2
    assert parse_train(["--n-envs", "33", "--total-timesteps", "330"]).args.workers == 1
    assert parse_train(["--device", "cuda"]).args.workers == 1
    assert parse_train(["--workers", "1"]).args.workers == 1
    monkeypatch.setattr(config, "usable_cores", lambda: 1)
    assert parse_train([]).args.workers == 1
    monkeypatch.setattr(config, "usable_cores", lambda: 16)
    assert parse_train(["--device", "cpu"]).args.workers == 2
    import torch as th

    monkeypatch.setattr(th.cuda, "is_available", lambda: True)
    assert parse_train([]).args.workers == 1
    assert config.TrainArgs().workers is None
