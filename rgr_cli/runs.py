"""The layout of a run folder, and how ``evaluate.py`` turns a run folder or a model file into a policy.

``RUN/config.json`` (the arguments), ``RUN/checkpoints/`` (see :mod:`rgr_cli.checkpoints`), ``RUN/stages/``
(the final model of each curriculum stage), ``RUN/model.zip`` (the final model), ``RUN/tb/`` (TensorBoard),
``RUN/progress.csv``, ``RUN/media/`` (GIFs), ``RUN/eval/`` (tables), ``RUN/wandb/``.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from sb3_rgr import recipes

from .config import METHOD_LABELS, Scenario, TrainArgs, args_from_record, env_options, stages_of
from .errors import CLIError

if TYPE_CHECKING:
    from .checkpoints import CheckpointError

CONFIG = "config.json"
MODEL = "model.zip"
CHECKPOINTS = "checkpoints"
STAGES = "stages"
TENSORBOARD = "tb"
PROGRESS = "progress.csv"
MEDIA = "media"
EVAL = "eval"
RUNS_ROOT = Path("runs")


def run_name(args: TrainArgs) -> str:
    """CleanRL-style ``{task}__{method}__{seed}__{unix time}``; a run of the opponents' side, or of both, says so
    after the task (``predator-prey-prey__...``, ``predator-prey-self-play__...``)."""
    task = args.task if args.learn in (None, recipes.SIDES[args.task][0]) else f"{args.task}-{args.learn}"
    if args.self_play:
        task = f"{args.task}-self-play"
    return f"{task}__{args.method}__{args.seed}__{int(time.time())}"


def save_config(run_dir: Path, args: TrainArgs, name: str) -> None:
    payload = {"run_name": name, "args": dataclasses.asdict(args)}
    tmp = run_dir / f".{CONFIG}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, run_dir / CONFIG)


def load_config(run_dir: Path) -> tuple[TrainArgs, str]:
    """The arguments and run name saved in a run folder (in this version's options: :func:`args_from_record`)."""
    path = run_dir / CONFIG
    try:
        payload = json.loads(path.read_text())
        recorded = payload["args"]
    except FileNotFoundError:
        raise CLIError(f"{run_dir} is not a run folder of train.py (no {CONFIG})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise CLIError(f"{path} is unreadable: {exc}") from None
    try:
        args = args_from_record(recorded)
    except CLIError as exc:
        raise CLIError(f"{path}: {exc}") from None
    except (ValueError, TypeError) as exc:
        raise CLIError(f"{path} is unreadable: {exc}") from None
    return args, payload.get("run_name", run_dir.name)


def newest_run(root: Path = RUNS_ROOT) -> Path:
    """The most recently modified run folder under ``root`` that has a checkpoint (for a bare ``--resume``)."""
    from .checkpoints import CheckpointManager

    candidates = [d for d in root.glob("*") if (d / CONFIG).is_file() and CheckpointManager(d / CHECKPOINTS).list()]
    if not candidates:
        raise CLIError(f"--resume found no run with a checkpoint under {root}/; pass --run-dir")
    return max(candidates, key=lambda d: (d / CONFIG).stat().st_mtime)


@dataclass(frozen=True)
class PolicyRef:
    """A trained policy to evaluate: its model file and what it was trained on."""

    label: str
    method: str
    model_path: Path
    task: str
    trained_on: Scenario
    max_cycles: int
    run_dir: Path | None
    side: str | None = None
    """The side it plays (``None``: the task's team)."""
    env_options: dict = field(default_factory=dict)
    """The task options of its training games beside the scenario (:func:`~rgr_cli.model.env_options`): the density
    and the observation's options, which a game it plays must give (the wall distances of the local frame)."""

    @property
    def plays_team(self) -> bool:
        """Whether it plays the task's team (predators, defenders) rather than its opponents."""
        return self.side in (None, recipes.SIDES[self.task][0])


def saved_method(policy_class: object, policy_kwargs: dict) -> str | None:
    """The method of a model file from its policy class and ``policy_kwargs`` (what ``RGRPPO.save`` writes, with
    or without train.py): ``EntityMLPPolicy`` is mlp, ``RGRPolicy`` is cpf-rgr or transfer by its
    ``opponent_graph`` (the class default when the kwargs leave it out); ``None`` when neither tells."""
    if "opponent_slots" in policy_kwargs:
        return "mlp"
    if "opponent_graph" not in policy_kwargs and isinstance(policy_class, type):
        from sb3_rgr.policies import EntityMLPPolicy, RGRPolicy

        if issubclass(policy_class, EntityMLPPolicy):
            return "mlp"
        if issubclass(policy_class, RGRPolicy):
            # A subclass that passes its arguments on through **kwargs keeps RGRPolicy's default.
            params = inspect.signature(policy_class).parameters
            if "opponent_graph" not in params:
                params = inspect.signature(RGRPolicy).parameters
            policy_kwargs = {**policy_kwargs, "opponent_graph": params["opponent_graph"].default}
    if "opponent_graph" in policy_kwargs:
        return "cpf-rgr" if policy_kwargs["opponent_graph"] else "transfer"
    return None


def _method_of(path: Path, override: str) -> str:
    from .checkpoints import CheckpointError, read_model_info

    try:
        data = read_model_info(path)
    except CheckpointError as exc:  # a sound archive whose content SB3 cannot read
        raise CLIError(f"{exc.path} is unusable: {exc.reason}") from None
    found = saved_method(data.get("policy_class"), data.get("policy_kwargs") or {})
    if found is not None:
        if override != "auto" and override != found:
            raise CLIError(f"{path} holds a {found} policy, not {override}")
        return found
    if override == "auto":
        raise CLIError(f"cannot tell the method of {path}; pass --method")
    return override


def _run_of(path: Path) -> Path | None:
    """The run folder that a model file lies in (``RUN/model.zip``, ``RUN/checkpoints/*``, ``RUN/stages/*``)."""
    for folder in (path.parent, path.parent.parent):
        if (folder / CONFIG).is_file():
            return folder
    return None


def _newest_good_checkpoint(run_dir: Path) -> tuple[Path, dict] | None:
    """The newest checkpoint of a run that passes the full check, found silently; ``None`` when none does."""
    from .checkpoints import CheckpointError, CheckpointManager

    try:
        return CheckpointManager(run_dir / CHECKPOINTS, warn=lambda message: None).latest()
    except CheckpointError:
        return None


def _is_final(state: dict, args: TrainArgs) -> bool:
    """Whether a checkpoint was written at the end of the run's last stage: then it holds the weights of
    ``model.zip``, which is written from the same model right after it with no update in between."""
    return state.get("stage") == len(stages_of(args)) - 1 and bool(state.get("stage_done"))


def _describe(checkpoint: tuple[Path, dict], args: TrainArgs) -> str:
    """A checkpoint's path with its place in the run, for the console."""
    path, state = checkpoint
    final = ", the final weights" if _is_final(state, args) else ", before the end of training"
    return (f"{path} (stage {state['stage'] + 1}/{len(stages_of(args))} {state['scenario']}, "
            f"{state['steps']} env steps{final})")


def _broken(error: CheckpointError, run_dir: Path | None) -> CLIError:
    """The one-line error for an unusable model file, naming the newest good checkpoint of its run instead."""
    message = f"{error.path} is unusable: {error.reason}"
    if run_dir is None:
        return CLIError(message)
    checkpoint = _newest_good_checkpoint(run_dir)
    if checkpoint is None:
        return CLIError(f"{message}; run {run_dir} has no good checkpoint to evaluate instead")
    return CLIError(f"{message}; evaluate the newest good checkpoint of run {run_dir} instead: "
                    f"{_describe(checkpoint, load_config(run_dir)[0])}")


def _run_model(run_dir: Path, args: TrainArgs) -> tuple[Path, Scenario]:
    """The model file of a run folder to evaluate and the scenario it was trained on last.

    A run still training (no ``model.zip`` yet) gives its newest good checkpoint. A broken ``model.zip`` is
    replaced only by a checkpoint with the same weights, said on one line; an older policy is never evaluated
    in its place (its numbers would pass for the run's), the error names it instead."""
    from .checkpoints import CheckpointError, CheckpointManager, check_archive

    model = run_dir / MODEL
    if not model.is_file():
        try:
            latest = CheckpointManager(run_dir / CHECKPOINTS, warn=lambda m: print(m, flush=True)).latest()
        except CheckpointError as exc:
            raise CLIError(str(exc)) from None
        if latest is None:
            raise CLIError(f"{run_dir} has neither {MODEL} nor a checkpoint yet")
        return latest[0], Scenario.parse(latest[1]["scenario"])
    try:
        check_archive(model)
    except CheckpointError as exc:
        checkpoint = _newest_good_checkpoint(run_dir)
        if checkpoint is None or not _is_final(checkpoint[1], args):
            raise _broken(exc, run_dir) from None
        print(f"warning: {model} is unusable: {exc.reason}; evaluating {_describe(checkpoint, args)} instead",
              flush=True)
        return checkpoint[0], Scenario.parse(checkpoint[1]["scenario"])
    return model, stages_of(args)[-1]


def _onnx_policy(path: Path, task: str) -> PolicyRef:
    """The :class:`PolicyRef` of an ONNX graph written by :func:`~rgr_cli.model.export_onnx` (its metadata)."""
    from sb3_rgr.onnx_player import OnnxPolicy

    meta = OnnxPolicy(path).metadata
    saved = meta.get("task")
    if saved is None and task == "auto":
        raise CLIError(f"{path} names no task (not written by evaluate.py --export-onnx); pass --task")
    if task not in ("auto", saved) and saved is not None:
        raise CLIError(f"{path} was trained on {saved}, not {task}")
    run_task = saved if task == "auto" else task
    method = meta.get("method", "cpf-rgr")
    default = Scenario(*recipes.DEFAULT_SIZES[run_task])
    trained_on = Scenario.parse(meta["trained_on"]) if "trained_on" in meta else default
    return PolicyRef(f"{METHOD_LABELS[method]} (ONNX)", method, path, run_task, trained_on,
                     int(meta.get("max_cycles", 50)), None, meta.get("side"), json.loads(meta.get("env_options", "{}")))


def resolve_policy(target: str, method: str = "auto", task: str = "auto") -> PolicyRef:
    """A run folder (its final model, else its newest good checkpoint) or a model / checkpoint ``.zip``; a
    broken model file is a :class:`CLIError` that names the newest good checkpoint of its run."""
    from .checkpoints import CheckpointError, check_archive, read_model_info, read_trainer_state

    path = Path(target)
    if path.suffix == ".onnx" and path.is_file():
        return _onnx_policy(path, task)
    if path.is_dir():
        args, _ = load_config(path)
        if task not in ("auto", args.task):
            raise CLIError(f"{path} was trained on {args.task}, not {task}")
        model, trained_on = _run_model(path, args)
        found = _method_of(model, method)
        return PolicyRef(METHOD_LABELS[found], found, model, args.task, trained_on, args.max_cycles, path, args.learn,
                         env_options(args))
    if not path.is_file():
        raise CLIError(f"no such run folder or model file: {target}")
    try:
        check_archive(path)
    except CheckpointError as exc:
        raise _broken(exc, _run_of(path)) from None
    found = _method_of(path, method)
    try:
        state = read_trainer_state(path)
    except CheckpointError:
        state = None
    side, options = None, {}
    if state is not None:
        run_task, trained_on = state["task"], Scenario.parse(state["scenario"])
        try:
            recorded = args_from_record(state.get("args", {}))
        except CLIError as exc:
            raise CLIError(f"{path}: {exc}") from None
        max_cycles, side = recorded.max_cycles, recorded.learn
        options = env_options(recorded, state.get("stage"))  # a curriculum stage's file plays that stage's games
        if task not in ("auto", run_task):
            raise CLIError(f"{path} was trained on {run_task}, not {task}")
    else:
        from envs.tasks import side_of_env_name

        info = read_model_info(path)
        # RGRPPO.save records the env's versioned name; files saved before it did need --task.
        saved_task, side = side_of_env_name(info.get("env_name")) or (None, None)
        if task == "auto" and saved_task is None:
            raise CLIError(f"{path} names no task (not written by train.py, nor by RGRPPO.save from one of this "
                           "package's envs); pass --task (and --agents/--opponents)")
        if task not in ("auto", saved_task) and saved_task is not None:
            raise CLIError(f"{path} was trained on {saved_task}, not {task}")
        run_task, max_cycles = (saved_task if task == "auto" else task), 50
        from sb3_rgr import layout

        space = info.get("observation_space")
        trained_on = Scenario(*layout.check_space(space))
        if space[layout.SELF].shape[0] == 8:  # the wall distances of the local frame follow the position and velocity
            options = {"wall_view": recipes.WALL_VIEW}
        if layout.has_identities(space):  # the file's tables hold the nearest entities: play it with as many
            options["observed_allies"], options["observed_opponents"] = layout.table_rows(space)
        if side not in (None, recipes.SIDES[run_task][0]):  # the space is the opponents' own: M agents, N opponents
            trained_on = Scenario(trained_on.n_opponents, trained_on.n_agents)
    return PolicyRef(METHOD_LABELS[found], found, path, run_task, trained_on, max_cycles, None, side, options)
