"""The arguments of ``train.py`` and ``evaluate.py``, the paper presets, and their validation.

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
PresetName = Literal["none", "paper-predator-prey", "paper-defender-attacker", "cpu-predator-prey",
                     "cpu-defender-attacker"]

TASK_NAMES: tuple[str, ...] = recipes.TASKS
REWARD_NAMES: tuple[str, ...] = ("team", "individual")
# Measured with pilot runs (docs/cli.md): per-agent credit pays in predator-prey, the team reward in defender-attacker.
TASK_REWARDS = recipes.TASK_REWARDS
METHOD_NAMES: tuple[str, ...] = recipes.METHODS
METHOD_LABELS = {
    "cpf-rgr": "CPF-RGR", "transfer": "TRANSFER", "mlp": "MLP", "greedy": "Greedy (scripted)", "random": "Random",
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
class TrainArgs:
    """Train CPF-RGR, TRANSFER or the MLP baseline on predator-prey or defender-attacker.

    With no arguments: CPF-RGR on predator-prey 5v2, 1.6M environment steps on two workers (about 10 minutes of a
    2-core CPU), then an evaluation table (MR / SR / EL). --preset paper-predator-prey / paper-defender-attacker runs
    the paper's curriculum, --preset cpu-predator-prey / cpu-defender-attacker a curriculum sized for a CPU.
    Budgets count environment steps (one step of one game).
    """

    task: Task = "predator-prey"
    """Which adversarial task to train on."""
    agents: int | None = None
    """Team size of a single-stage run (task default: 5 predators / 2 defenders); ignored with --curriculum."""
    opponents: int | None = None
    """Number of opponents of a single-stage run (task default: 2 prey / 3 attackers); ignored with --curriculum."""
    method: Method = "cpf-rgr"
    """cpf-rgr: the full relational graph reasoning model; transfer: the TRANSFER baseline (no opponent graph); mlp:
    plain shared-parameter PPO over the flattened entity rows, nearest first (no graph, no communication; its input
    width is fixed by the first stage, so a curriculum keeps the first stage's slot counts)."""
    preset: PresetName = "none"
    """paper-*: the paper's settings (curriculum, PPO, 128 envs x 128 steps); cpu-*: curricula sized for a 2-core CPU
    (predator-prey: the default run, then short mixed stages 10v4+5v2 -> 15v5+5v2; defender-attacker: 3v5 with every
    teammate and attacker in view, then a short 3v5+2v3 stage). Other options override a preset."""
    curriculum: str = ""
    """Comma-separated stages such as 5v2,7v3; each stage starts from the previous stage's weights. A stage written
    5v2+10v4 is mixed: one scenario per --workers process (rank 0 the first), every update averaging the gradients
    of games of every size; its logs, rolling success rate and stage file follow the first."""
    total_timesteps: int | None = recipes.ENV_STEPS
    """Environment steps of the whole run (one step of one game; stages share it evenly); a multiple of --n-envs.
    Takes precedence over --updates-per-stage; None: use --updates-per-stage. Task default: 1.6M on predator-prey,
    2M on defender-attacker."""
    updates_per_stage: int | None = None
    """PPO updates (rollouts of --n-envs x --n-steps) per curriculum stage, used when --total-timesteps is None."""
    stage_steps: str = ""
    """Environment steps of each curriculum stage, comma-separated, one per stage (e.g. 2000000,307200); each a
    multiple of --n-envs. Takes precedence over --total-timesteps and --updates-per-stage."""
    stage_learning_rates: str = ""
    """Learning rate of each curriculum stage, comma-separated, one per stage (e.g. 1e-3,3e-4,3e-4: fine-tuning
    stages at a lower rate); each follows --lr-schedule within its stage. Empty: --learning-rate for every stage."""
    stage_until_success: float | None = None
    """End a stage early once the rolling success rate (last 100 episodes) reaches this fraction, e.g. 0.95."""
    init_from: str | None = None
    """A model .zip (or a run folder: its model.zip) whose weights the first trained stage starts from, with a fresh
    optimiser (fine-tuning); it must have this run's architecture."""
    start_stage: int = 1
    """Begin at this curriculum stage (1-based): the stages before it count as done, --init-from being their result
    (e.g. a curriculum preset continued from a finished default run, stage 1 being that run)."""
    n_envs: int = _TUNED.n_envs
    """Parallel games; the VecEnv has --n-envs x team-size rows."""
    n_steps: int = _TUNED.n_steps
    """Steps per game in one rollout; one PPO update uses --n-envs x --n-steps environment steps."""
    seed: int = 0
    """Seed of the model and of the environments."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Torch device; auto takes CUDA when available."""
    run_dir: str | None = None
    """Where checkpoints, logs and results go (default: runs/{task}__{method}__{seed}__{time})."""
    backend: Literal["native", "supersuit"] = "native"
    """native: one batched step for all games; supersuit: the canonical PettingZoo -> SuperSuit path (slower)."""
    track: bool = False
    """Log to Weights & Biases (offline automatically without a login); TensorBoard is always written."""
    wandb_project: str = "sb3-rgr"
    """W&B project."""
    wandb_entity: str | None = None
    """W&B entity (team or user)."""
    wandb_group: str | None = None
    """W&B group (default: the run name; sweep.py puts all trials of a sweep in one group)."""
    resume: bool = False
    """Continue the run in --run-dir (or the newest matching run under runs/) from its newest good checkpoint."""

    learning_rate: float = _TUNED.learning_rate
    """Adam learning rate."""
    lr_schedule: Literal["constant", "linear"] = _TUNED.lr_schedule
    """constant: --learning-rate throughout; linear: --learning-rate until --lr-decay-from, then linearly down
    towards 0 at the end of each curriculum stage."""
    lr_decay_from: float = _TUNED.lr_decay_from
    """With --lr-schedule linear: the fraction f0 of each stage's budget where the decay starts; the update that
    starts at fraction f >= f0 uses (1 - f) / (1 - f0) x --learning-rate (0: decay from the first update)."""
    n_minibatches: int = _TUNED.n_minibatches
    """Minibatches per PPO epoch; a minibatch holds whole teams, so its size in rows follows the team size."""
    n_epochs: int = _TUNED.n_epochs
    """PPO epochs per update."""
    gamma: float = _TUNED.gamma
    """Discount factor."""
    gae_lambda: float = _TUNED.gae_lambda
    """GAE lambda."""
    clip_range: float = _TUNED.clip_range
    """PPO clipping range."""
    ent_coef: float = _TUNED.ent_coef
    """Entropy coefficient (paper: 0.01; 0.003 measured 2-3 points higher at this budget, docs/cli.md)."""
    vf_coef: float = _TUNED.vf_coef
    """Value loss coefficient (paper: 0.5)."""
    max_grad_norm: float = _TUNED.max_grad_norm
    """Gradient clipping norm."""
    pred_coef: float = _TUNED.pred_coef
    """Coefficient of the auxiliary opponent-state prediction loss (cpf-rgr only)."""
    beta: float = _TUNED.beta
    """Weight of the intrinsic prediction reward (paper: 0.01; cpf-rgr only)."""
    intrinsic_sign: float = _TUNED.intrinsic_sign
    """Sign of the intrinsic reward: -1 rewards accurate prediction, +1 rewards surprise (cpf-rgr only)."""
    hidden_dim: int = _TUNED.hidden_dim
    """Width of the entity encoders, attention and heads (mlp: width of its two hidden layers)."""
    lstm_dim: int | None = _TUNED.lstm_dim
    """State size of the opponent LSTM (cpf-rgr only; None: hidden-dim // 2)."""
    n_heads: int = _TUNED.n_heads
    """Attention heads of the communication transformer."""
    n_hops: int = _TUNED.n_hops
    """Communication hops K (paper: 3)."""
    comm_range: float | None = _TUNED.comm_range
    """Agents farther apart than this do not communicate (None: everyone talks to everyone)."""
    share_extractor: bool = _TUNED.share_extractor
    """One features extractor for the policy and the value function (cpf-rgr / transfer). Off by default: with its
    own extractor the value function stops competing with the policy for one representation (pilot runs: SR 27 % vs
    2 % on predator-prey and 31 % vs 2 % on defender-attacker at 0.3M env steps); see --critic."""
    critic: Literal["graph", "transfer", "mlp"] = _TUNED.critic
    """cpf-rgr / transfer with their own value extractor: what that extractor is. graph: the policy's architecture
    (own weights); transfer: without the opponent graph (cpf-rgr: a TRANSFER-sized critic); mlp: the MLP baseline's
    nearest-first flat rows through one layer (the default: it learned faster per sample than a graph critic in
    3-seed pilots, at 0.6x its compute per update; docs/cli.md)."""
    critic_view: Literal["policy", "all"] = _TUNED.critic_view
    """cpf-rgr / transfer with --critic mlp: the value function's slots. policy: the nearest teammates and opponents
    that the policy's locality keeps (--nearest-allies / --nearest-opponents); all: every teammate and opponent of
    the stage's scenario. In a curriculum the slots grow with the stages (the new slots start at zero weight, so a
    stage starts from the value function the last one ended with); the policy's view is not changed."""
    opponent_summary: Literal["lstm", "mean"] = _TUNED.opponent_summary
    """cpf-rgr: how the opponent relation graph's output is summarised per agent: the paper's LSTM over the
    opponents (nearest first; the paper presets and --preset cpu-defender-attacker) or mean (a projected mean over the
    kept alive opponents; both tasks' default: zero-shot on bigger teams ahead of the LSTM on predator-prey, and at or
    above the MLP baseline on every seed and size on defender-attacker, 3 seeds each)."""
    relation_residual: bool = _TUNED.relation_residual
    """cpf-rgr: the opponent relation graph adds each opponent's own encoding back to its aggregated message, so the
    LSTM and the predictor see every opponent's own state from the first update (--no-relation-residual: the
    paper's eq. 6 as written; behaviour cloning 84.6 -> 95.2 % action accuracy on predator-prey, docs/cli.md)."""
    nearest_allies: int | None = _TUNED.nearest_allies
    """cpf-rgr / transfer: locality: each agent reasons over (relation graph) and hears (communication) only its this
    many nearest teammates, so its cost and its view do not grow with the team (None: every teammate, the paper's
    form; task default: the training scenario's own teammates, 4 on predator-prey and 1 on defender-attacker, which
    changes nothing at the default 5v2 / 2v3 and keeps a policy's view on bigger teams the size it trained with)."""
    nearest_opponents: int | None = _TUNED.nearest_opponents
    """cpf-rgr / transfer: locality: each agent attends to, relates, predicts and summarises only its this many
    nearest alive opponents (None: every opponent, the paper's form; task default: 2 prey, 3 attackers, which
    changes nothing at the default 5v2 / 2v3)."""
    max_cycles: int = _TUNED.max_cycles
    """Episode limit in steps."""
    clock: bool = False
    """Time-aware episodes: every agent's self row carries the fraction of the episode left, and the limit ends an
    episode as a termination (PPO does not bootstrap through it). Without it the agents cannot tell a capture at step
    45 from one at step 55, which counts as a failure. Off: on predator-prey it learned faster for 0.3M env steps,
    then fell far behind (docs/cli.md)."""
    reward: Reward | None = None
    """Training reward: individual (per-agent credit: own potential-based distance shaping, capture credit to the
    catcher, the team's success bonus / failure penalty) or team (every agent gets the team reward). None: the one
    that measured best for the task, individual for predator-prey and team for defender-attacker (docs/cli.md).
    SR and EL do not depend on it; evaluation tables report MR under the team reward."""

    shaping_gamma: float | None = None
    """Discount of the individual reward's potential-based shaping ``shaping_gamma * phi(s') - phi(s)``
    (None: --gamma)."""

    checkpoint_every: int = 10
    """Write a checkpoint every this many updates (and always at the end of a stage)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk (older ones are deleted after a newer one is safely written)."""
    gif_every: int = 100
    """With --track: log a rendered episode GIF every this many updates (0: never)."""
    eval_episodes: int = 1000
    """Episodes of the evaluation printed at the end (0: skip it)."""
    eval_envs: int = 100
    """Parallel games of that evaluation."""
    torch_threads: int = 1
    """torch.set_num_threads (0: leave torch's default)."""
    workers: int | None = None
    """Training processes (data-parallel PPO, one per core; CPU only): each plays --n-envs / workers of the games
    and trains on its share of every minibatch, the gradients averaged between them; the same PPO update sizes.
    None: 2 on a CPU run where this process may use 2 or more cores and --n-envs is even (the default run measured
    faster end to end with both cores, README), else 1; the run's config.json records the number chosen."""
    rank_scenarios: str = ""
    """Mixed-size training: one scenario per --workers process, comma-separated (e.g. 5v2,20v6), the first being the
    run's own (single-stage runs): every update averages the gradients of games of every size; logs, the rolling
    success rate and the final evaluation are the first scenario's."""
    progress: bool = True
    """Show a live progress bar (a line per checkpoint instead when stderr is not a terminal)."""


PAPER_PPO = dict(
    n_envs=128,
    n_steps=128,
    total_timesteps=None,
    updates_per_stage=5000,
    # The paper states only the loss weights and the rollout size; the rest follows TRANSFER's code.
    learning_rate=1e-4,
    lr_schedule="constant",
    n_epochs=4,
    n_minibatches=32,
    gamma=0.99,
    gae_lambda=0.95,
    clip_range=0.2,
    ent_coef=0.01,
    vf_coef=0.5,
    max_grad_norm=0.5,
    beta=0.01,
    hidden_dim=128,
    n_hops=3,
    nearest_allies=None,
    nearest_opponents=None,
    opponent_summary="lstm",
    checkpoint_every=50,
)

# Curricula sized for a 2-core CPU: a first stage at the default budget and rate, then short mixed stages at a lower
# rate, each from the stage before, in which rank 1 of the two workers keeps playing the task's default size.
# Measured (docs/cli.md, "The CPU presets"): one size at a time at the default rate forgot the small teams
# (defender-attacker 2v3 95.8 -> 84.8 %), the mixed stages at 3e-4 did not. Predator-prey starts with the default
# run; defender-attacker with 3v5 and the locality of that team (2 teammates, 5 attackers), since policies
# fine-tuned from 2v3 stayed at 89-93 % on 3v5 whatever the stage budget, critic or view, and the 3v5-first pair
# reached 94-96 % there and 98-99 % at 5v8 on 3 of 3 seeds; its first stage at 3M env steps instead of 2M gave
# 96.7-98.0 % at 3v5 on 3 seeds (docs/cli.md, "The 3v5-first defender-attacker preset"), with the training SR still
# rising at 3M on every seed, so it trains 4M (seed 1 in the study: 96.7 -> 98.0 % at 3v5). It keeps the paper's LSTM
# summary where the task's default run takes a mean: through this curriculum the mean was behind on 2 of 2 seeds at
# 3v5 (97.8 / 97.0 against 98.6 / 98.0 %), 2v3 and 2v4 (docs/cli.md). Sizes in between and beyond are tested, not
# trained.
CPU_CURRICULA: dict[str, dict[str, str | int]] = {
    "predator-prey": dict(curriculum="5v2,10v4+5v2,15v5+5v2", stage_steps="1600000,307200,307200",
                          stage_learning_rates="1e-3,3e-4,3e-4", workers=2),
    "defender-attacker": dict(curriculum="3v5,3v5+2v3", stage_steps="4000000,307200",
                              stage_learning_rates="1e-3,3e-4", workers=2, nearest_allies=2, nearest_opponents=5,
                              opponent_summary="lstm"),
}

PRESETS: dict[str, dict] = {
    "paper-predator-prey": dict(task="predator-prey", curriculum=PAPER_CURRICULA["predator-prey"], **PAPER_PPO),
    "paper-defender-attacker": dict(
        task="defender-attacker", curriculum=PAPER_CURRICULA["defender-attacker"], **PAPER_PPO
    ),
    "cpu-predator-prey": dict(task="predator-prey", **CPU_CURRICULA["predator-prey"]),
    "cpu-defender-attacker": dict(task="defender-attacker", **CPU_CURRICULA["defender-attacker"]),
}

# Options that define what is trained; a resumed run must keep them.
STRUCTURAL_FIELDS = (
    "task", "method", "agents", "opponents", "curriculum", "preset", "n_envs", "n_steps", "seed", "backend",
    "hidden_dim", "lstm_dim", "n_heads", "n_hops", "comm_range", "max_cycles", "total_timesteps", "updates_per_stage",
    "clock", "reward", "shaping_gamma", "share_extractor", "critic", "critic_view", "opponent_summary",
    "relation_residual", "nearest_allies", "nearest_opponents", "stage_steps", "init_from", "start_stage",
    "workers", "rank_scenarios", "stage_learning_rates",
)


def train_defaults(task: str = "predator-prey") -> TrainArgs:
    """train.py's defaults on ``task``: the class defaults with the task's own tuned settings
    (:data:`sb3_rgr.recipes.TASK_SETTINGS`)."""
    tuned = recipes.tuned(task)
    return TrainArgs(task=task, total_timesteps=recipes.TASK_ENV_STEPS[task],
                     **{name: getattr(tuned, name) for name in recipes.TASK_SPECIFIC})


def preset_defaults(name: str, base: TrainArgs | None = None, task: str | None = None) -> TrainArgs:
    """The argument defaults of a preset (``"none"``: the embedded default run) on ``task`` (``None``: the
    preset's task, else the default one); a preset's own settings win over the task's."""
    if base is None:
        base = train_defaults(task or PRESETS.get(name, {}).get("task", "predator-prey"))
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
    """The training reward mode of a run (``--reward``, else the task's default)."""
    return args.reward or TASK_REWARDS[args.task]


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


def shaping_gamma_of(args: TrainArgs) -> float:
    """The discount of the individual reward's shaping (``--shaping-gamma``, else the learner's ``--gamma``)."""
    return args.gamma if args.shaping_gamma is None else args.shaping_gamma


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
    stages = stages_of(args)
    for name in ("n_envs", "n_steps", "n_minibatches", "n_epochs", "hidden_dim", "n_heads", "max_cycles",
                 "checkpoint_every", "keep_checkpoints", "eval_envs"):
        _require(getattr(args, name) >= 1, f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("n_hops", "gif_every", "eval_episodes", "torch_threads", "seed"):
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
    _require(args.shaping_gamma is None or 0.0 <= args.shaping_gamma <= 1.0,
             f"--shaping-gamma must be in [0, 1], got {args.shaping_gamma}")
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
    if args.comm_range is not None:
        _finite("comm-range", args.comm_range)
        _require(args.comm_range > 0, f"--comm-range must be > 0, got {args.comm_range}")


@dataclass
class EvalArgs:
    """Evaluate trained policies (and the random and greedy reference teams): MR, SR and EL with 95% CIs."""

    runs: Annotated[list[str], tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR_OR_MODEL")] = field(
        default_factory=list
    )
    """Run directories or model/checkpoint .zip files; several are compared side by side."""
    episodes: int = 1000
    """Episodes per scenario and policy, counted exactly (0: no evaluation, e.g. with --plot alone)."""
    agents: int | None = None
    """Team size to test (default: the size the run finished with)."""
    opponents: int | None = None
    """Number of opponents to test (default: the size the run finished with)."""
    scenarios: str = ""
    """Comma-separated scenarios to test, e.g. 5v1,5v3,7v3 (overrides --agents/--opponents)."""
    method: Literal["auto", "cpf-rgr", "transfer", "mlp"] = "auto"
    """Architecture of a bare model file without a run config (auto: read it from the file)."""
    task: Literal["auto", "predator-prey", "defender-attacker"] = "auto"
    """Task to test on (auto: the run's task; required for reference rows without a run)."""
    generalize: bool = False
    """Test every policy on fewer and more opponents and other team sizes (the paper's Table III / Fig. 4)."""
    references: bool = True
    """Add the random team and the greedy scripted team as reference rows."""
    n_envs: int = 100
    """Games run in parallel."""
    seed: int = 10_000
    """Seed of the test episodes (distinct from training seeds)."""
    deterministic: bool = True
    """Take the most likely action (--no-deterministic samples from the policy)."""
    max_cycles: int | None = None
    """Episode limit (default: the run's)."""
    device: Literal["auto", "cpu", "cuda"] = "cpu"
    """Torch device of the policies."""
    out_dir: str | None = None
    """Where results.md/.csv/.json (generalization.* with --generalize) and figures go (default: RUN/eval of the
    first run, runs/eval without one)."""
    render: str | None = None
    """Write one test episode as a GIF to this path: every given policy and the greedy team (not with
    --no-references) play the same seeded episode (--seed, first scenario), side by side in that order, each panel
    with its own caption; a panel whose episode ends early holds its last frame. Without a policy: the greedy team."""
    plot: bool = False
    """Draw the training curves of the given runs (success rate and return against env steps) to a PNG."""
    torch_threads: int = 1
    """torch.set_num_threads (0: leave torch's default)."""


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
    _require(bool(args.runs) or args.task != "auto",
             "give a run directory or model file, or --task for the reference teams alone")
    _require(not args.plot or bool(args.runs), "--plot needs at least one run directory")
