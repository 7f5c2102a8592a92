"""The arguments of ``train.py`` and ``evaluate.py``, the presets, and their validation.

Both scripts share :class:`Scenario`, the task names and the method names defined here; every check of a
user-given value lives in :func:`validate_train` / :func:`validate_eval` so a bad value is one line of error.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from sb3_rgr import recipes

from .errors import CLIError

Task = Literal["predator-prey", "defender-attacker"]
Method = Literal["cpf-rgr", "transfer", "mlp"]
Reward = Literal["team", "individual"]
Critic = Literal["shared", "mlp", "graph", "transfer"]
Side = Literal["predators", "prey", "defenders", "attackers"]
PresetName = Literal["none", "paper-predator-prey", "paper-defender-attacker", "cpu-predator-prey",
                     "cpu-defender-attacker", "cpu-swarm"]

TASK_NAMES: tuple[str, ...] = recipes.TASKS
REWARD_NAMES: tuple[str, ...] = ("team", "individual")
TASK_REWARDS = recipes.TASK_REWARDS
METHOD_NAMES: tuple[str, ...] = recipes.METHODS
METHOD_LABELS = {
    "cpf-rgr": "CPF-RGR", "transfer": "TRANSFER", "mlp": "MLP", "greedy": "Greedy (scripted)", "random": "Random",
    "scripted": "Scripted rule",
}
DEFAULT_SIZES = recipes.DEFAULT_SIZES
PAPER_CURRICULA = {
    "predator-prey": "5v2,7v3,10v4,15v5,20v6",
    "defender-attacker": "2v3,3v5,5v8,7v10,10v15",
}

# train.py's defaults: the library's tuned recipe (sb3_rgr.recipes), so the CLI and a recipe cannot drift apart.
# The class defaults are the default task's; train_defaults(task) gives another task's.
_TUNED = recipes.tuned("predator-prey")


@dataclass(frozen=True)
class Scenario:
    """A team size against a number of opponents, written ``NvM`` (``5v2``: 5 agents, 2 opponents)."""

    n_agents: int
    n_opponents: int

    def __str__(self) -> str:
        return f"{self.n_agents}v{self.n_opponents}"

    @classmethod
    def parse(cls, text: str) -> Scenario:
        m = re.fullmatch(r"\s*(\d+)\s*(?:v|vs\.?|x)\s*(\d+)\s*", text, flags=re.IGNORECASE)
        if not m:
            raise CLIError(f"cannot read scenario {text!r}; write it as AGENTSvOPPONENTS, e.g. 5v2")
        scenario = cls(int(m.group(1)), int(m.group(2)))
        if scenario.n_agents < 1 or scenario.n_opponents < 1:
            raise CLIError(f"scenario {text!r} needs at least 1 agent and 1 opponent")
        return scenario


def rank_scenario(args: TrainArgs, stage: int, rank: int) -> Scenario:
    """The scenario data-parallel rank ``rank`` plays in curriculum stage ``stage`` (0-based): its part of a mixed
    stage (``5v2+10v4``) or its --rank-scenarios entry, else the stage's own."""
    mix = stage_mixes(args)[stage]
    if len(mix) > 1:
        return mix[rank]
    return parse_scenarios(args.rank_scenarios)[rank] if args.rank_scenarios else mix[0]


def parse_scenarios(text: str) -> list[Scenario]:
    """``"5v2,7v3"`` -> ``[Scenario(5, 2), Scenario(7, 3)]``; an empty string gives an empty list."""
    return [Scenario.parse(part) for part in text.split(",") if part.strip()]


def parse_stages(text: str) -> list[tuple[Scenario, ...]]:
    """A curriculum: ``"5v2,5v2+10v4"`` -> ``[(Scenario(5, 2),), (Scenario(5, 2), Scenario(10, 4))]``; a stage
    written ``A+B`` is a mixed stage (one scenario per data-parallel worker); an empty string gives no stage."""
    return [tuple(Scenario.parse(p) for p in part.split("+")) for part in text.split(",") if part.strip()]


def stage_label(mix: tuple[Scenario, ...]) -> str:
    """How a stage is written: ``5v2`` or ``5v2+10v4``."""
    return "+".join(str(s) for s in mix)


@dataclass
class RunOptions:
    """Where the run goes and what it runs on."""

    preset: PresetName = "none"
    """paper-*: the paper's model, settings and curricula; cpu-*: curricula for a 2-core CPU (docs/presets.md)."""
    seed: int = 0
    """Seed of the model and of the environments."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Torch device; auto takes CUDA when available."""
    workers: int | None = None
    """Data-parallel training processes, CPU only (None: 2 on a CPU with 2+ cores and an even --n-envs, else 1)."""
    torch_threads: int = 1
    """torch.set_num_threads (0: leave torch's default)."""
    backend: Literal["native", "supersuit"] = "native"
    """native: one batched step for all games; supersuit: PettingZoo -> SuperSuit (slower)."""
    run_dir: str | None = None
    """Run folder (None: a new one, runs/{run name})."""
    resume: bool = False
    """Continue the run in --run-dir (or the newest under runs/) from its newest good checkpoint."""
    init_from: str | None = None
    """A model .zip or run folder whose weights the first trained stage starts from (fresh optimiser)."""
    checkpoint_every: int = 10
    """Checkpoint every this many updates and after a stage."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""
    eval_episodes: int = 1000
    """Episodes of the evaluation printed at the end (0: none)."""
    eval_envs: int = 100
    """Parallel games of that evaluation."""


@dataclass
class TaskOptions:
    """The task, the learning team and the method."""

    task: Task = "predator-prey"
    """The adversarial task."""
    agents: int | None = None
    """Team size, single stage (None: 5 predators / 2 defenders)."""
    opponents: int | None = None
    """Opponents, single stage (None: 2 prey / 3 attackers)."""
    method: Method = "cpf-rgr"
    """cpf-rgr: the full model; transfer: without the opponent graph; mlp: the MLP baseline."""
    learn: Side | None = None
    """The side that trains (None: the predators / defenders; prey, attackers: the opponents' side)."""
    opponent_policy: str | None = None
    """The other side, frozen in the env: a model .zip, run folder or pool a.zip,scripted=0.2 (None: its rule)."""
    self_play: bool = False
    """Both sides train by turns, each against a pool of the other's snapshots and its scripted rule."""
    reward: Reward | None = None
    """Training reward: individual (per-agent credit) or team (None: individual on predator-prey, else team)."""
    max_cycles: int = _TUNED.max_cycles
    """Episode limit in steps (--density: in 5v2's arena)."""
    density: float | None = None
    """Entities per area vs 5v2's: arenas grow with teams."""
    frame: Literal["world", "local"] = _TUNED.frame
    """world: reads its position; local: wall distances."""
    sensing_range: float | None = _TUNED.sensing_range
    """Farther entities are out of view and communication."""
    observe: Annotated[Literal["all", "nearest"], tyro.conf.arg(metavar="all|nearest")] = _TUNED.observe
    """nearest: the env sends only the --nearest-* entities."""


@dataclass
class PPOOptions:
    """The PPO update and the budget (environment steps: one step of one game)."""

    total_timesteps: int | None = recipes.ENV_STEPS
    """Env steps of the whole run, shared evenly by the stages (task default: 1.6M / 2M; None: --updates-per-stage)."""
    n_envs: int = _TUNED.n_envs
    """Parallel games (the VecEnv has --n-envs x team-size rows)."""
    n_steps: int = _TUNED.n_steps
    """Steps per game in one rollout; an update uses --n-envs x --n-steps env steps."""
    learning_rate: float = _TUNED.learning_rate
    """Adam learning rate."""
    lr_schedule: Literal["constant", "linear"] = _TUNED.lr_schedule
    """linear: held to --lr-decay-from, then down to 0."""
    lr_decay_from: float = _TUNED.lr_decay_from
    """Fraction of each stage where the linear decay starts."""
    n_minibatches: int = _TUNED.n_minibatches
    """Minibatches per epoch (each holds whole teams)."""
    n_epochs: int = _TUNED.n_epochs
    """PPO epochs per update."""
    gamma: float = _TUNED.gamma
    """Discount (also the individual reward's shaping discount)."""
    gae_lambda: float = _TUNED.gae_lambda
    """GAE lambda."""
    clip_range: float = _TUNED.clip_range
    """PPO clipping range."""
    ent_coef: float = _TUNED.ent_coef
    """Entropy coefficient."""
    vf_coef: float = _TUNED.vf_coef
    """Value loss coefficient."""
    max_grad_norm: float = _TUNED.max_grad_norm
    """Gradient clipping norm."""
    pred_coef: float = _TUNED.pred_coef
    """Weight of the opponent-prediction loss (cpf-rgr)."""
    beta: float = _TUNED.beta
    """Weight of the intrinsic prediction reward (cpf-rgr)."""
    intrinsic_sign: float = _TUNED.intrinsic_sign
    """-1 rewards accurate prediction, +1 surprise (cpf-rgr)."""


@dataclass
class ModelOptions:
    """The architecture (docs/plugin.md); how its defaults were chosen: docs/decisions/."""

    hidden_dim: int = _TUNED.hidden_dim
    """Width of the encoders, attention and heads (mlp: of its two hidden layers)."""
    lstm_dim: int | None = _TUNED.lstm_dim
    """LSTM state size (None: hidden-dim // 2; cpf-rgr)."""
    n_heads: int = _TUNED.n_heads
    """Attention heads of the communication transformer."""
    n_hops: int = _TUNED.n_hops
    """Communication hops K."""
    comm_range: float | None = _TUNED.comm_range
    """Agents farther apart do not communicate (None: everyone talks to everyone)."""
    critic: Critic = _TUNED.critic
    """The value function (cpf-rgr / transfer): shared (the policy's extractor), or its own mlp, graph or transfer."""
    opponent_summary: Literal["lstm", "mean"] = _TUNED.opponent_summary
    """How the opponent graph's output is summarised: the paper's LSTM or a projected mean (cpf-rgr)."""
    relation_residual: bool = _TUNED.relation_residual
    """The relation graph adds each opponent's own encoding to its message (cpf-rgr; off: eq. 6)."""
    nearest_allies: int | None = _TUNED.nearest_allies
    """Locality: each agent reasons over and hears only this many nearest teammates (None: all)."""
    nearest_opponents: int | None = _TUNED.nearest_opponents
    """Locality: each agent reasons over only this many nearest alive opponents (None: all)."""


@dataclass
class CurriculumOptions:
    """Stages, each from the last one's weights."""

    curriculum: str = ""
    """Stages such as 5v2,7v3; a stage 5v2+10v4 plays one scenario per --workers process."""
    updates_per_stage: int | None = None
    """PPO updates per stage when --total-timesteps is None."""
    stage_steps: str = ""
    """Env steps of each stage, comma-separated (wins over the other budgets)."""
    stage_learning_rates: str = ""
    """Learning rate of each stage, comma-separated (empty: --learning-rate)."""
    stage_sensing_ranges: str = ""
    """Sensing range per stage, comma-separated (none: all)."""
    stage_until_success: float | None = None
    """End a stage at this rolling success rate (100 episodes)."""
    start_stage: int = 1
    """Begin at this stage (1-based; --init-from: the rest)."""
    rank_scenarios: str = ""
    """Single-stage mixed sizes: one scenario per --workers process, the run's own first."""


@dataclass
class LoggingOptions:
    """Progress, TensorBoard (always written) and Weights & Biases."""

    progress: bool = True
    """A live progress bar (a line per checkpoint when stderr is not a terminal)."""
    track: bool = False
    """Log to Weights & Biases (offline without a login)."""
    wandb_project: str = "sb3-rgr"
    """W&B project."""
    wandb_entity: str | None = None
    """W&B entity (team or user)."""
    wandb_group: str | None = None
    """W&B group (default: the run name)."""
    gif_every: int = 100
    """With --track: a GIF every this many updates (0: never)."""


GROUPS: dict[str, type] = {
    "run": RunOptions, "task": TaskOptions, "ppo": PPOOptions, "model": ModelOptions,
    "curriculum": CurriculumOptions, "logging": LoggingOptions,
}
"""The option groups of ``train.py --help``, in order."""


@dataclass
class TrainArgs(LoggingOptions, CurriculumOptions, ModelOptions, PPOOptions, TaskOptions, RunOptions):
    """Every option of ``train.py`` in one flat record, the union of the option groups: what the trainer reads and
    a run folder's ``config.json`` records."""


@dataclass
class TrainCommand:
    """Train CPF-RGR, TRANSFER or the MLP baseline on predator-prey or defender-attacker, then print the MR / SR / EL
    table. With no option: CPF-RGR on predator-prey 5v2, 1.6M env steps, about 10 minutes on a 2-core CPU."""

    run: RunOptions = field(default_factory=RunOptions)
    task: Annotated[TaskOptions, tyro.conf.arg(name="task-and-team")] = field(default_factory=TaskOptions)
    ppo: Annotated[PPOOptions, tyro.conf.arg(name="PPO")] = field(default_factory=PPOOptions)
    model: ModelOptions = field(default_factory=ModelOptions)
    curriculum: CurriculumOptions = field(default_factory=CurriculumOptions)
    logging: LoggingOptions = field(default_factory=LoggingOptions)

    @classmethod
    def of(cls, args: TrainArgs) -> TrainCommand:
        """The command line whose defaults are ``args``."""
        return cls(**{name: group(**{f.name: getattr(args, f.name) for f in dataclasses.fields(group)})
                      for name, group in GROUPS.items()})

    def flat(self) -> TrainArgs:
        """The options as one :class:`TrainArgs`."""
        return TrainArgs(**{k: v for name in GROUPS for k, v in vars(getattr(self, name)).items()})


# The paper's curriculum, PPO, model and reward (docs/presets.md): every setting of sb3_rgr.recipes.PAPER.
PAPER_SETTINGS = dict(
    **{f.name: getattr(recipes.PAPER, f.name) for f in dataclasses.fields(recipes.Settings)},
    reward=recipes.PAPER_REWARD, total_timesteps=None, updates_per_stage=5000, checkpoint_every=50,
)

# Curricula sized for a 2-core CPU (docs/presets.md): a first stage at the default budget and rate, then short mixed
# stages at a lower rate, each from the stage before, in which rank 1 of the two workers keeps playing a small size.
# Defender-attacker starts on 3v5 with that team's locality and the paper's LSTM summary. Why: docs/decisions/.
CPU_CURRICULA: dict[str, dict[str, str | int]] = {
    "predator-prey": dict(curriculum="5v2,10v4+5v2,15v5+5v2", stage_steps="1600000,307200,307200",
                          stage_learning_rates="1e-3,3e-4,3e-4", workers=2),
    "defender-attacker": dict(curriculum="3v5,3v5+2v3", stage_steps="4000000,307200",
                              stage_learning_rates="1e-3,3e-4", workers=2, nearest_allies=2, nearest_opponents=5,
                              opponent_summary="lstm"),
}

# Predator-prey swarms (docs/swarms.md): 5v2's density in arenas that grow with the teams and the local frame; the
# default run's first stage in full view, then short mixed stages on bigger teams within a sensing range of 2, rank 1
# keeping 5v2 (docs/decisions/0035-swarm-full-view-first.md).
SWARM: dict[str, str | int | float] = dict(
    curriculum="5v2,20v8+5v2,50v20+5v2", stage_steps="1600000,307200,102400", stage_learning_rates="1e-3,3e-4,3e-4",
    workers=2, density=1.0, frame="local", stage_sensing_ranges="none,2,2",
)

PRESETS: dict[str, dict] = {
    "paper-predator-prey": dict(task="predator-prey", curriculum=PAPER_CURRICULA["predator-prey"], **PAPER_SETTINGS),
    "paper-defender-attacker": dict(
        task="defender-attacker", curriculum=PAPER_CURRICULA["defender-attacker"], **PAPER_SETTINGS
    ),
    "cpu-predator-prey": dict(task="predator-prey", **CPU_CURRICULA["predator-prey"]),
    "cpu-defender-attacker": dict(task="defender-attacker", **CPU_CURRICULA["defender-attacker"]),
    "cpu-swarm": dict(task="predator-prey", **SWARM),
}

# Options that define what is trained; a resumed run must keep them.
STRUCTURAL_FIELDS = (
    "task", "method", "agents", "opponents", "curriculum", "preset", "n_envs", "n_steps", "seed", "backend",
    "hidden_dim", "lstm_dim", "n_heads", "n_hops", "comm_range", "max_cycles", "total_timesteps", "updates_per_stage",
    "reward", "critic", "opponent_summary", "relation_residual", "nearest_allies", "nearest_opponents", "stage_steps",
    "init_from", "start_stage", "workers", "rank_scenarios", "stage_learning_rates", "learn", "opponent_policy",
    "self_play", "density", "frame", "sensing_range", "stage_sensing_ranges", "observe",
)

REMOVED_OPTIONS: dict[str, object] = {"clock": False, "shaping_gamma": None, "critic_view": "policy"}
"""Options that earlier versions recorded in run folders and model files, each with the value that trains what
this version trains (:func:`args_from_record`)."""


def args_from_record(recorded: dict) -> TrainArgs:
    """The :class:`TrainArgs` of a recorded ``args`` dict (a run folder's ``config.json``, a checkpoint's trainer
    state), written by this version or an earlier one.

    ``share_extractor=True`` becomes ``critic="shared"``; an option that no longer exists is dropped at its old
    default (``shaping_gamma`` also at the run's ``gamma``, ``critic_view`` wherever no MLP critic read it); any
    other recorded value of it trained something this version cannot, and is a :class:`CLIError`.
    """
    saved = dict(recorded)
    if saved.pop("share_extractor", False):
        saved["critic"] = "shared"
    mlp_critic = saved.get("critic", _TUNED.critic) == "mlp" and saved.get("method") != "mlp"
    for name, default in REMOVED_OPTIONS.items():
        value = saved.pop(name, default)
        harmless = (name == "shaping_gamma" and value == saved.get("gamma", _TUNED.gamma)) or (
            name == "critic_view" and not mlp_critic)
        if value != default and not harmless:
            raise CLIError(f"the run was trained with --{name.replace('_', '-')} {value!r}, an option this version "
                           "no longer has; train it again")
    known = {f.name for f in dataclasses.fields(TrainArgs)}
    return TrainArgs(**{k: v for k, v in saved.items() if k in known})


def train_defaults(task: str = "predator-prey", learn: str | None = None) -> TrainArgs:
    """train.py's defaults on ``task`` for the side ``learn`` (``None``: the team): the class defaults with the
    side's own tuned settings (:func:`sb3_rgr.recipes.tuned`)."""
    tuned = recipes.tuned(task, learn)
    return TrainArgs(task=task, learn=learn, total_timesteps=recipes.TASK_ENV_STEPS[task],
                     **{name: getattr(tuned, name) for name in recipes.TASK_SPECIFIC})


def preset_defaults(name: str, base: TrainArgs | None = None, task: str | None = None,
                    learn: str | None = None) -> TrainArgs:
    """The argument defaults of a preset (``"none"``: the embedded default run) on ``task`` (``None``: the
    preset's task, else the default one) for the side ``learn``; a preset's own settings win over the task's."""
    if base is None:
        base = train_defaults(task or PRESETS.get(name, {}).get("task", "predator-prey"), learn)
    if name == "none":
        return dataclasses.replace(base, preset="none")
    if name not in PRESETS:
        raise CLIError(f"unknown preset {name!r}; choose one of {['none', *PRESETS]}")
    return dataclasses.replace(base, preset=name, **PRESETS[name])


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def default_workers(args: TrainArgs) -> int:
    """``--workers``' value when none is given: 2 on a CPU run with 2 usable cores and an even ``--n-envs``, else 1.

    ``--device auto`` asks torch whether CUDA is there (data-parallel PPO runs on the CPU only).
    """
    if args.device == "cuda" or args.n_envs % 2 or usable_cores() < 2:
        return 1
    if args.device == "auto":
        import torch as th

        if th.cuda.is_available():
            return 1
    return 2


def worker_count(args: TrainArgs) -> int:
    """The data-parallel processes of a run: ``--workers``, where ``None`` (not yet chosen: parse_train chooses it
    with :func:`default_workers`) is one process."""
    return args.workers or 1


def reward_of(args: TrainArgs) -> str:
    """The training reward mode of a run (``--reward``, else the task's default; the opponents' side is paid the
    opposite of the team reward, which the env computes in its team mode)."""
    if not team_learns(args):
        return "team"
    return args.reward or TASK_REWARDS[args.task]


def learner_side(args: TrainArgs) -> str:
    """The side that a run trains (``--learn``, else the task's team)."""
    return args.learn or recipes.SIDES[args.task][0]


def team_learns(args: TrainArgs) -> bool:
    """Whether a run trains the task's team (predators, defenders) rather than its opponents."""
    return learner_side(args) == recipes.SIDES[args.task][0]


def learner_scenario(args: TrainArgs, scenario: Scenario) -> Scenario:
    """The learner's own team size and opponents in ``scenario`` (written, as always, team v opponents): the
    scenario itself when the team learns, ``MvN`` when the opponents do."""
    return scenario if team_learns(args) else Scenario(scenario.n_opponents, scenario.n_agents)


def parse_opponent_pool(text: str) -> list[tuple[str | None, float]]:
    """``--opponent-policy`` as ``(model or None for the scripted rule, share)`` pairs: members separated by commas,
    ``scripted`` for the side's rule, each optionally ``=SHARE``; the members without a share split the rest evenly
    (``"scripted=0.25,a.zip,b.zip"`` -> 0.25, 0.375, 0.375)."""
    members: list[tuple[str | None, float | None]] = []
    for item in (part.strip() for part in text.split(",")):
        target, _, share = item.rpartition("=") if "=" in item else (item, "", "")
        if not target:
            raise CLIError(f"--opponent-policy {text}: write members as MODEL or MODEL=SHARE, comma-separated")
        try:
            value = float(share) if share else None
        except ValueError:
            raise CLIError(f"--opponent-policy {text}: the share of {target} must be a number, got {share!r}") from None
        if value is not None and not 0 <= value <= 1:
            raise CLIError(f"--opponent-policy {text}: a share must be in [0, 1], got {value}")
        members.append((None if target == "scripted" else target, value))
    given = sum(v for _, v in members if v is not None)
    open_shares = [m for m in members if m[1] is None]
    if given > 1 + 1e-9 or (not open_shares and abs(given - 1) > 1e-9):
        raise CLIError(f"--opponent-policy {text}: the shares must sum to 1, got {given:g}")
    rest = (1 - given) / len(open_shares) if open_shares else 0.0
    return [(target, rest if value is None else value) for target, value in members]


def parse_stage_learning_rates(text: str) -> list[float]:
    """``"1e-3,3e-4"`` -> ``[0.001, 0.0003]``; an empty string gives an empty list."""
    try:
        return [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise CLIError(f"cannot read --stage-learning-rates {text!r}; write numbers separated by commas") from None


def learning_rate_at(args: TrainArgs, stage_fraction: float, stage: int = 0) -> float:
    """The learning rate of the update that starts at ``stage_fraction`` (0 to 1) of curriculum stage ``stage``'s
    budget (0-based): the stage's rate (--stage-learning-rates, else --learning-rate) through the library's
    :class:`~sb3_rgr.recipes.HeldThenLinear` at the progress remaining ``1 - stage_fraction``."""
    rates = parse_stage_learning_rates(args.stage_learning_rates)
    rate = rates[stage] if rates else args.learning_rate
    if args.lr_schedule == "linear":
        return recipes.HeldThenLinear(rate, args.lr_decay_from)(1.0 - stage_fraction)
    return rate


def stage_mixes(args: TrainArgs) -> list[tuple[Scenario, ...]]:
    """The scenarios of every curriculum stage, one per data-parallel worker in a mixed stage (``5v2+10v4``), else
    one (one stage when --curriculum is empty)."""
    stages = parse_stages(args.curriculum)
    if stages:
        return stages
    default_n, default_m = DEFAULT_SIZES[args.task]
    return [(Scenario(args.agents or default_n, args.opponents or default_m),)]


def stages_of(args: TrainArgs) -> list[Scenario]:
    """The scenario of every curriculum stage: a mixed stage's first one (rank 0's), which its logs, rolling success
    rate, stage file and evaluation follow."""
    return [mix[0] for mix in stage_mixes(args)]


def parse_stage_steps(text: str) -> list[int]:
    """``"2000000,307200"`` -> ``[2000000, 307200]``; an empty string gives an empty list."""
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise CLIError(f"cannot read --stage-steps {text!r}; write whole numbers separated by commas") from None


def init_model_path(args: TrainArgs) -> Path | None:
    """The model file of ``--init-from`` (a run folder stands for its ``model.zip``), or ``None``."""
    if args.init_from is None:
        return None
    path = Path(args.init_from)
    return path / "model.zip" if path.is_dir() else path


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise CLIError(message)


def _finite(name: str, value: float) -> None:
    _require(math.isfinite(value), f"--{name} must be a finite number, got {value!r}")


def validate_train(args: TrainArgs) -> None:
    """Raise :class:`CLIError` naming the first bad option."""
    _require(args.task in TASK_NAMES, f"unknown task {args.task!r}; choose one of {TASK_NAMES}")
    _require(args.method in METHOD_NAMES, f"unknown method {args.method!r}; choose one of {METHOD_NAMES}")
    _require(args.opponent_summary in ("lstm", "mean"),
             f"unknown opponent summary {args.opponent_summary!r}; choose lstm or mean")
    _require(args.reward is None or args.reward in REWARD_NAMES,
             f"unknown reward {args.reward!r}; choose one of {REWARD_NAMES}")
    for name in ("agents", "opponents"):
        value = getattr(args, name)
        _require(value is None or value >= 1, f"--{name} must be >= 1, got {value}")
    sides = recipes.SIDES[args.task]
    _require(args.learn is None or args.learn in sides,
             f"--learn {args.learn}: {args.task} has the sides {' and '.join(sides)}")
    _require(team_learns(args) or args.reward in (None, "team"),
             f"--reward {args.reward}: the {args.learn} are paid the opposite of the team reward; drop --reward")
    _require(team_learns(args) or args.backend == "native", f"--learn {args.learn} needs --backend native")
    if args.self_play:
        for name, value, default in (("learn", args.learn, None), ("opponent_policy", args.opponent_policy, None),
                                     ("curriculum", args.curriculum, ""), ("init_from", args.init_from, None),
                                     ("rank_scenarios", args.rank_scenarios, ""), ("preset", args.preset, "none"),
                                     ("backend", args.backend, "native")):
            _require(value in (default, recipes.SIDES[args.task][0]) if name == "learn" else value == default,
                     f"--self-play trains both sides on one scenario: drop --{name.replace('_', '-')}")
        _require(args.total_timesteps is not None, "--self-play needs --total-timesteps (each side's budget)")
    stages = stages_of(args)
    for name in ("n_envs", "n_steps", "n_minibatches", "n_epochs", "hidden_dim", "n_heads", "n_hops", "max_cycles",
                 "checkpoint_every", "keep_checkpoints", "eval_envs"):
        _require(getattr(args, name) >= 1, f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("gif_every", "eval_episodes", "torch_threads", "seed"):
        _require(getattr(args, name) >= 0, f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    _require(args.workers is None or args.workers >= 1, f"--workers must be >= 1, got {args.workers}")
    if worker_count(args) > 1:
        _require(args.n_envs % args.workers == 0,
                 f"--n-envs ({args.n_envs}) must be a multiple of --workers ({args.workers}): each plays a share")
        _require(args.device != "cuda", "--workers > 1 runs on the CPU (gloo); drop --device cuda")
    for mix in stage_mixes(args):
        if len(mix) > 1:
            _require(len(mix) == args.workers,
                     f"mixed stage {stage_label(mix)} needs one --workers process per scenario: --workers "
                     f"{len(mix)}, got {args.workers}")
            _require(not args.rank_scenarios, "give mixed curriculum stages (5v2+10v4) or --rank-scenarios, not both")
    if args.stage_learning_rates:
        rates = parse_stage_learning_rates(args.stage_learning_rates)
        _require(len(rates) == len(stages), f"--stage-learning-rates gives {len(rates)} rates for {len(stages)} "
                                            f"stages ({args.stage_learning_rates!r})")
        _require(all(math.isfinite(r) and r > 0 for r in rates),
                 f"every --stage-learning-rates rate must be > 0, got {args.stage_learning_rates!r}")
    if args.rank_scenarios:
        mix = parse_scenarios(args.rank_scenarios)
        _require(len(mix) == args.workers,
                 f"--rank-scenarios gives {len(mix)} scenarios for --workers {args.workers}: one per worker")
        _require(len(stages) == 1, "--rank-scenarios mixes team sizes in a single-stage run (one --agents / "
                                   "--opponents, or --init-from a finished stage)")
        _require(mix[0] == stages[0], f"--rank-scenarios: the first scenario is the run's own ({stages[0]}), "
                                      f"got {mix[0]}")
    _require(args.hidden_dim % args.n_heads == 0,
             f"--hidden-dim ({args.hidden_dim}) must be a multiple of --n-heads ({args.n_heads})")
    if args.stage_steps:  # it takes precedence over both other budgets
        steps = parse_stage_steps(args.stage_steps)
        _require(len(steps) == len(stages),
                 f"--stage-steps gives {len(steps)} budgets for {len(stages)} stages ({args.stage_steps!r})")
        for budget in steps:
            _require(budget > 0 and budget % args.n_envs == 0,
                     f"every --stage-steps budget must be a positive multiple of --n-envs ({args.n_envs}), "
                     f"got {budget}")
    elif args.total_timesteps is not None:
        _require(args.total_timesteps > 0, f"--total-timesteps must be > 0, got {args.total_timesteps}")
        per_stage_quantum = args.n_envs * len(stages)
        _require(
            args.total_timesteps % per_stage_quantum == 0,
            f"--total-timesteps ({args.total_timesteps}) must be a multiple of --n-envs x stages "
            f"({args.n_envs} x {len(stages)} = {per_stage_quantum}) so every stage ends exactly on it",
        )
    else:
        _require(args.updates_per_stage is not None,
                 "give a budget: --total-timesteps or --updates-per-stage")
    if args.updates_per_stage is not None:
        _require(args.updates_per_stage >= 1, f"--updates-per-stage must be >= 1, got {args.updates_per_stage}")
    _require(1 <= args.start_stage <= len(stages),
             f"--start-stage must be in [1, {len(stages)}] (the stages of this run), got {args.start_stage}")
    _require(args.start_stage == 1 or args.init_from is not None,
             f"--start-stage {args.start_stage} skips stages: give their result with --init-from")
    init = init_model_path(args)
    _require(init is None or init.is_file(), f"--init-from: no model file at {init}")
    if args.stage_until_success is not None:
        _require(0.0 < args.stage_until_success <= 1.0,
                 f"--stage-until-success must be in (0, 1], got {args.stage_until_success}")
    for name in ("learning_rate", "lr_decay_from", "gamma", "gae_lambda", "clip_range", "ent_coef", "vf_coef",
                 "max_grad_norm", "pred_coef", "beta", "intrinsic_sign"):
        _finite(name.replace("_", "-"), getattr(args, name))
    _require(args.learning_rate > 0, f"--learning-rate must be > 0, got {args.learning_rate}")
    _require(0.0 <= args.lr_decay_from < 1.0, f"--lr-decay-from must be in [0, 1), got {args.lr_decay_from}")
    _require(0.0 <= args.gamma <= 1.0, f"--gamma must be in [0, 1], got {args.gamma}")
    _require(0.0 <= args.gae_lambda <= 1.0, f"--gae-lambda must be in [0, 1], got {args.gae_lambda}")
    _require(args.clip_range > 0, f"--clip-range must be > 0, got {args.clip_range}")
    _require(args.max_grad_norm > 0, f"--max-grad-norm must be > 0, got {args.max_grad_norm}")
    for name in ("ent_coef", "vf_coef", "pred_coef", "beta"):
        _require(getattr(args, name) >= 0, f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    _require(args.intrinsic_sign in (-1.0, 1.0), f"--intrinsic-sign must be -1 or 1, got {args.intrinsic_sign}")
    _require(args.lstm_dim is None or args.lstm_dim >= 1, f"--lstm-dim must be >= 1, got {args.lstm_dim}")
    _require(args.nearest_allies is None or args.nearest_allies >= 0,
             f"--nearest-allies must be >= 0 or None, got {args.nearest_allies}")
    _require(args.nearest_opponents is None or args.nearest_opponents >= 1,
             f"--nearest-opponents must be >= 1 or None, got {args.nearest_opponents}")
    if args.observe == "nearest":
        _require(args.nearest_allies != 0 and (args.nearest_allies, args.nearest_opponents) != (None, None),
                 "--observe nearest sends the entities the locality keeps: it needs --nearest-allies >= 1 (or None) "
                 f"and a limit on either, got {args.nearest_allies} and {args.nearest_opponents}")
    if args.comm_range is not None:
        _finite("comm-range", args.comm_range)
        _require(args.comm_range > 0, f"--comm-range must be > 0, got {args.comm_range}")
    validate_arena(args.task, args.density, args.sensing_range)
    if args.stage_sensing_ranges:
        ranges = parse_stage_sensing_ranges(args.stage_sensing_ranges)
        _require(args.sensing_range is None, "give --sensing-range or --stage-sensing-ranges, not both")
        _require(len(ranges) == len(stages), f"--stage-sensing-ranges gives {len(ranges)} ranges for {len(stages)} "
                                             f"stages ({args.stage_sensing_ranges!r})")
        for value in ranges:
            validate_arena(args.task, None, value)


def settings_of(args: TrainArgs) -> recipes.Settings:
    """The recipe settings of a run: the library's :class:`~sb3_rgr.recipes.Settings` read from its options (which
    take their defaults from :data:`~sb3_rgr.recipes.TUNED`)."""
    return recipes.Settings(**{f.name: getattr(args, f.name) for f in dataclasses.fields(recipes.Settings)})


def parse_stage_sensing_ranges(text: str) -> list[float | None]:
    """``"none,2,2"`` -> ``[None, 2.0, 2.0]``; an empty string gives an empty list."""
    try:
        return [None if part.strip().lower() == "none" else float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise CLIError(f"cannot read --stage-sensing-ranges {text!r}; write numbers or none, comma-separated") from None


def sensing_range_at(args: TrainArgs, stage: int | None = None) -> float | None:
    """The sensing range of curriculum stage ``stage`` (0-based; ``None``: the last, the one a run's final model
    plays): ``--stage-sensing-ranges``, else ``--sensing-range``."""
    ranges = parse_stage_sensing_ranges(args.stage_sensing_ranges)
    if not ranges:
        return args.sensing_range
    return ranges[-1 if stage is None else stage]


def env_options(args: TrainArgs, stage: int | None = None) -> dict:
    """The task options of a run's games in curriculum stage ``stage`` (0-based; ``None``: the last) beside the
    scenario, limit and reward (``make_env``'s ``options``): ``--density`` and the observation's options
    (:func:`sb3_rgr.recipes.env_options`, with the stage's sensing range)."""
    settings = dataclasses.replace(settings_of(args), sensing_range=sensing_range_at(args, stage))
    options = recipes.env_options(settings)
    if args.density is not None:
        options["density"] = args.density
    return options


def validate_arena(task: str, density: float | None, sensing_range: float | None) -> None:
    """Raise :class:`CLIError` for a bad ``--density`` or ``--sensing-range``."""
    if density is not None:
        _finite("density", density)
        _require(density > 0, f"--density must be > 0, got {density}")
        _require(task == "predator-prey", f"--density is a predator-prey option ({task}'s base and spawn ring do not "
                                          "scale with the arena)")
    if sensing_range is not None:
        _finite("sensing-range", sensing_range)
        _require(sensing_range > 0, f"--sensing-range must be > 0, got {sensing_range}")


@dataclass
class EvalTargets:
    """What to test: policies, task and scenarios."""

    runs: Annotated[list[str], tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR_OR_MODEL")] = field(
        default_factory=list
    )
    """Run folders or model / checkpoint .zip files; several are compared side by side."""
    method: Literal["auto", "cpf-rgr", "transfer", "mlp"] = "auto"
    """Architecture of a model file that does not say (auto: read it from the file)."""
    task: Literal["auto", "predator-prey", "defender-attacker"] = "auto"
    """Task to test on (auto: the run's; needed for the reference teams alone)."""
    agents: int | None = None
    """Team size to test (None: the size the run finished with)."""
    opponents: int | None = None
    """Opponents to test (None: the number the run finished with)."""
    scenarios: str = ""
    """Comma-separated scenarios to test, e.g. 5v1,5v3,7v3 (wins over --agents / --opponents)."""
    generalize: bool = False
    """Fewer and more opponents and agents around the trained scenario (the paper's Table III / Fig. 4)."""
    references: bool = True
    """Add the random and the greedy scripted team as reference rows."""
    cross_play: bool = False
    """Play every given policy of the team against every given policy of the opponents, scripted rules included."""
    opponent_policy: str | None = None
    """The other side of the policies tested, frozen: a model .zip, run folder or pool (None: its scripted rule)."""


@dataclass
class EvalEpisodes:
    """The test episodes."""

    episodes: int = 1000
    """Episodes per scenario and policy, counted exactly (0: no evaluation, e.g. with --plot alone)."""
    n_envs: int = 100
    """Games run in parallel."""
    seed: int = 10_000
    """Seed of the test episodes (away from training seeds)."""
    deterministic: bool = True
    """Take the most likely action (--no-deterministic samples from the policy)."""
    max_cycles: int | None = None
    """Episode limit (None: the run's; with a density, the limit in 5v2's arena)."""
    density: float | None = None
    """Predator-prey: entities per unit of area relative to 5v2's, the arena growing with the teams (None: the
    run's)."""
    sensing_range: float | None = None
    """Entities farther than this are out of every agent's observation (None: the run's)."""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """Torch device of the policies."""
    torch_threads: int = 1
    """torch.set_num_threads (0: leave torch's default)."""


@dataclass
class EvalOutputs:
    """Tables, figures and GIFs."""

    out_dir: str | None = None
    """Where results.* / generalization.* and figures go (None: RUN/eval of the first run, else runs/eval)."""
    render: str | None = None
    """Write one test episode as a GIF here: every policy and the greedy team side by side on the same episode."""
    plot: bool = False
    """Draw the training curves (success rate and return against env steps) of the given runs."""
    export_onnx: str | None = None
    """Write the first policy here as an ONNX graph for any team size (sb3_rgr.onnx_player plays it)."""


EVAL_GROUPS: dict[str, type] = {"targets": EvalTargets, "episodes": EvalEpisodes, "outputs": EvalOutputs}
"""The option groups of ``evaluate.py --help``, in order."""


@dataclass
class EvalArgs(EvalOutputs, EvalEpisodes, EvalTargets):
    """Every option of ``evaluate.py`` in one flat record, the union of its option groups."""


@dataclass
class EvalCommand:
    """Evaluate trained policies beside the random and greedy reference teams: MR, SR and EL with 95% intervals."""

    targets: Annotated[EvalTargets, tyro.conf.arg(name="policy-and-scenario")] = field(default_factory=EvalTargets)
    episodes: Annotated[EvalEpisodes, tyro.conf.arg(name="test-episode")] = field(default_factory=EvalEpisodes)
    outputs: Annotated[EvalOutputs, tyro.conf.arg(name="output")] = field(default_factory=EvalOutputs)

    def flat(self) -> EvalArgs:
        """The options as one :class:`EvalArgs`."""
        return EvalArgs(**{k: v for name in EVAL_GROUPS for k, v in vars(getattr(self, name)).items()})


def validate_eval(args: EvalArgs) -> None:
    """Raise :class:`CLIError` naming the first bad option."""
    _require(args.episodes >= 0, f"--episodes must be >= 0, got {args.episodes}")
    _require(args.n_envs >= 1, f"--n-envs must be >= 1, got {args.n_envs}")
    _require(args.seed >= 0, f"--seed must be >= 0, got {args.seed}")
    _require(args.torch_threads >= 0, f"--torch-threads must be >= 0, got {args.torch_threads}")
    for name in ("agents", "opponents", "max_cycles"):
        value = getattr(args, name)
        _require(value is None or value >= 1, f"--{name.replace('_', '-')} must be >= 1, got {value}")
    parse_scenarios(args.scenarios)
    validate_arena("predator-prey" if args.task == "auto" else args.task, args.density, args.sensing_range)
    _require(bool(args.runs) or args.task != "auto",
             "give a run directory or model file, or --task for the reference teams alone")
    _require(not args.plot or bool(args.runs), "--plot needs at least one run directory")
