"""The tuned training recipe of every task and method: what ``python train.py`` trains, for your own SB3 code.

:class:`~sb3_rgr.rgr_ppo.RGRPPO`'s class defaults are the paper's (lr 1e-4 constant, entropy 0.01, 128 x 128
rollouts, one shared extractor); they are slow learners at a CPU budget. The settings below (:data:`TUNED` and
:data:`TASK_SETTINGS`) are the ones ``train.py`` uses by default; :data:`PAPER` holds the paper's settings, what
``train.py --preset paper-*`` trains (docs/presets.md). How each tuned value was chosen: docs/decisions/. ::

    import envs
    from sb3_rgr import RGRPPO, recipes

    recipe = recipes.get("predator-prey", "cpf-rgr", n_agents=5, n_opponents=2)
    venv = envs.make_vec_env(recipe.task, **recipe.env_kwargs, seed=0)
    model = RGRPPO(recipe.policy, venv, **recipe.model_kwargs, seed=0)
    model.learn(recipe.total_timesteps)

This module is the one table both use: ``rgr_cli``'s ``TrainArgs`` takes its defaults from :func:`tuned`,
:data:`ENV_STEPS`, :data:`TASK_REWARDS` and :data:`DEFAULT_SIZES`, and builds its models with
:func:`policy_kwargs` and :func:`ppo_kwargs`, so train.py and a recipe cannot drift apart. It imports neither
torch nor SB3 (train.py reads it before parsing its command line).

**The learning rate.** train.py runs each curriculum stage as one PPO update per ``model.learn`` call and sets the
rate of the update that starts at the fraction ``f`` of its stage's budget to ``lr * min(1, (1 - f) / (1 - f0))``
(held until ``f0 = lr_decay_from``, then linearly down towards 0). A plain ``model.learn(total)`` calls SB3's
schedule with ``progress_remaining = 1 - num_timesteps / total`` *after* each rollout, one rollout later than the
update's start. :class:`HeldThenLinear` adds that rollout back (``lead``), so ``model.learn(recipe.total_timesteps)``
on the recipe's env gives every update the rate train.py gives it for a one-stage run with the same budget. One
difference stays: train.py ends a stage exactly on its budget with a shorter last rollout, while SB3 always collects
whole rollouts (1.6M env steps are 390 rollouts of 64 x 64 and a part; ``learn`` collects 391 full ones, the last one
at the rate train.py's short one gets). A curriculum is one recipe (and one ``learn`` call) per stage.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

TASKS: tuple[str, ...] = ("predator-prey", "defender-attacker")
METHODS: tuple[str, ...] = ("cpf-rgr", "transfer", "mlp")
POLICIES: dict[str, str] = {"cpf-rgr": "RGRPolicy", "transfer": "RGRPolicy", "mlp": "EntityMLPPolicy"}
"""The ``RGRPPO`` policy alias of each method (TRANSFER is ``RGRPolicy`` with ``opponent_graph=False``)."""
TASK_REWARDS: dict[str, str] = {"predator-prey": "individual", "defender-attacker": "team"}
"""The training reward mode of each task (``envs.make_vec_env(..., reward=...)``): per-agent credit on predator-prey,
the team reward on defender-attacker (docs/decisions/)."""
DEFAULT_SIZES: dict[str, tuple[int, int]] = {"predator-prey": (5, 2), "defender-attacker": (2, 3)}
"""The training scenario ``(N agents, M opponents)`` of each task when none is given."""
TASK_ENV_STEPS: dict[str, int] = {"predator-prey": 1_600_000, "defender-attacker": 2_000_000}
"""The budget of each task, every method, in environment steps (one step of one game; SB3 counts ``N`` rows per
game step): about 10 minutes of train.py on two cores (defender-attacker's team of 2 costs less per game step)."""
ENV_STEPS: int = TASK_ENV_STEPS["predator-prey"]
"""The default task's budget (:data:`TASK_ENV_STEPS`)."""
EPISODE_WINDOW: int = 100
"""Episodes in SB3's rolling episode statistics (``stats_window_size`` counts rows, ``N`` per episode)."""


def _check_choice(kind: str, value: Any, choices: tuple[Any, ...]) -> None:
    if value not in choices:
        raise ValueError(f"unknown {kind} {value!r}; choose one of {choices}")


CRITICS: tuple[str, ...] = ("shared", "mlp", "graph", "transfer")
"""The value functions of CPF-RGR and TRANSFER (:attr:`Settings.critic`)."""
FRAMES: tuple[str, ...] = ("world", "local")
"""What a policy knows of its own place (:attr:`Settings.frame`)."""
WALL_VIEW: float = 2.0
"""The clip of the wall distances of the ``"local"`` frame: the default arena's half-size, so that in the default
arena the four distances tell the position exactly as often as a wall is within reach."""


@dataclass(frozen=True)
class Settings:
    """The settings of a recipe, named as train.py's options (``--n-envs`` is ``n_envs``, ...); :data:`TUNED`
    holds train.py's defaults, :data:`PAPER` the paper's, ``dataclasses.replace(TUNED, ...)`` or :func:`get`'s
    keyword arguments change some.

    :param n_envs: parallel games (the VecEnv has ``n_envs * N`` rows)
    :param n_steps: steps per game in one rollout
    :param learning_rate: Adam's learning rate (the held one with ``lr_schedule="linear"``)
    :param lr_schedule: ``"linear"``: held until ``lr_decay_from``, then linearly down to 0 (:class:`HeldThenLinear`);
        ``"constant"``: ``learning_rate`` throughout
    :param lr_decay_from: the fraction of the budget where the decay starts
    :param n_minibatches: minibatches per epoch; a minibatch holds whole teams (:func:`team_batch_size`)
    :param n_epochs: PPO epochs per update
    :param gamma: discount factor (also the individual reward's shaping discount, :attr:`Recipe.env_kwargs`)
    :param gae_lambda: GAE lambda
    :param clip_range: PPO clipping range
    :param ent_coef: entropy coefficient
    :param vf_coef: value loss coefficient
    :param max_grad_norm: gradient clipping norm
    :param pred_coef: weight of the auxiliary opponent-prediction loss (CPF-RGR)
    :param beta: weight of the intrinsic prediction reward (CPF-RGR)
    :param intrinsic_sign: -1 rewards accurate prediction, +1 rewards surprise
    :param hidden_dim: width of the entity encoders, attention and heads (MLP: of its two hidden layers)
    :param lstm_dim: state size of the opponent LSTM (``None``: ``hidden_dim // 2``)
    :param n_heads: attention heads of the communication transformer
    :param n_hops: communication hops K
    :param comm_range: agents farther apart do not communicate (``None``: everyone talks to everyone)
    :param critic: the value function of CPF-RGR / TRANSFER (:data:`CRITICS`): ``"shared"``, one extractor for
        the policy and the value function; or an extractor of its own: ``"mlp"`` (the MLP baseline's nearest-first
        rows, as many as the policy's locality keeps, through one layer), ``"graph"`` (the policy's architecture)
        or ``"transfer"`` (without the opponent graph)
    :param opponent_summary: ``"lstm"`` (the paper's, over the opponents nearest first) or ``"mean"`` (a projected
        mean over the kept opponents)
    :param relation_residual: the opponent relation graph adds each opponent's own encoding to its message
    :param nearest_allies: locality: each agent reasons over and hears only this many nearest teammates
        (``None``: every teammate, the paper's form); it also caps the MLP critic's teammate slots
    :param nearest_opponents: locality: each agent attends to only this many nearest alive opponents (``None``:
        every opponent); it also caps the MLP critic's opponent slots
    :param max_cycles: episode limit in steps
    :param frame: ``"world"``: the policy reads its own position in the world; ``"local"``: the env adds the
        distances to the walls (clipped at :data:`WALL_VIEW`) and the policy reads those instead of the position, so
        that what it sees does not depend on the arena's size (:func:`env_options`)
    :param sensing_range: entities farther than this are out of an agent's observation and communication
        (``None``: every entity is seen)
    :param observe: ``"all"``: the env sends every teammate and opponent; ``"nearest"``: only the ``nearest_allies``
        teammates and ``nearest_opponents`` opponents the policy keeps, with their identities, so that an
        observation costs ``O(k)`` rather than ``O(N + M)`` per agent (:func:`env_options`); the policy computes
        the same with either
    """

    n_envs: int = 64
    n_steps: int = 64
    learning_rate: float = 1e-3
    lr_schedule: Literal["constant", "linear"] = "linear"
    lr_decay_from: float = 0.5
    n_minibatches: int = 16
    n_epochs: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.003
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    pred_coef: float = 1.0
    beta: float = 0.01
    intrinsic_sign: float = -1.0
    hidden_dim: int = 64
    lstm_dim: int | None = None
    n_heads: int = 1
    n_hops: int = 3
    comm_range: float | None = None
    critic: Literal["shared", "mlp", "graph", "transfer"] = "mlp"
    opponent_summary: Literal["lstm", "mean"] = "mean"
    relation_residual: bool = True
    nearest_allies: int | None = 4
    nearest_opponents: int | None = 3
    max_cycles: int = 50
    frame: Literal["world", "local"] = "world"
    sensing_range: float | None = None
    observe: Literal["all", "nearest"] = "all"

    def __post_init__(self) -> None:
        _check_choice("lr_schedule", self.lr_schedule, ("constant", "linear"))
        _check_choice("critic", self.critic, CRITICS)
        _check_choice("opponent_summary", self.opponent_summary, ("lstm", "mean"))
        _check_choice("frame", self.frame, FRAMES)
        if self.sensing_range is not None and not self.sensing_range > 0:
            raise ValueError(f"sensing_range must be > 0 or None, got {self.sensing_range}")
        _check_choice("observe", self.observe, ("all", "nearest"))
        if self.observe == "nearest" and (self.nearest_allies == 0 or (
                self.nearest_allies is None and self.nearest_opponents is None)):
            raise ValueError("observe='nearest' sends the entities the locality keeps: it needs nearest_allies >= 1 or "
                             f"nearest_opponents set, got {self.nearest_allies} and {self.nearest_opponents}")
        if not 0.0 <= self.lr_decay_from < 1.0:
            raise ValueError(f"lr_decay_from must be in [0, 1), got {self.lr_decay_from}")


TUNED = Settings()
"""The tuned settings both tasks share; :func:`tuned` adds each task's own (:data:`TASK_SETTINGS`). Where they depart
from the paper (docs/presets.md): a 64 x 64 rollout, lr 1e-3 held then decayed, 16 minibatches, entropy 0.003, width
64, the value function's own MLP extractor, a mean summary of the opponents instead of the LSTM, the relation
residual and locality. The evidence for each: docs/decisions/."""

TASK_SETTINGS: dict[str, dict[str, Any]] = {
    "predator-prey": dict(nearest_opponents=2),
    "defender-attacker": dict(nearest_allies=1),
}
"""The settings where a task's tuned value differs from :data:`TUNED`: locality is the default training scenario's
own counts (5v2: 4 teammates, 2 prey; 2v3: 1 teammate, 3 attackers), so it changes nothing at that size and keeps a
policy's view on bigger teams the size it trained with (docs/decisions/)."""

PAPER = Settings(
    n_envs=128, n_steps=128, learning_rate=1e-4, lr_schedule="constant", lr_decay_from=0.5, n_minibatches=32,
    n_epochs=4, gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5,
    pred_coef=1.0, beta=0.01, intrinsic_sign=-1.0, hidden_dim=128, lstm_dim=None, n_heads=1, n_hops=3,
    comm_range=None, critic="shared", opponent_summary="lstm", relation_residual=False, nearest_allies=None,
    nearest_opponents=None, max_cycles=50,
)
"""The paper's settings, both tasks: what it states (128 x 128 rollouts, loss weights 0.5 / 1 / 0.01, beta 0.01,
K = 3, the LSTM summary, eq. 6 without a residual, every teammate and opponent in view, one actor-critic network),
and where it is silent TRANSFER's code (lr 1e-4, 4 epochs, 32 minibatches, hidden 128, gamma 0.99, GAE 0.95, clip
0.2, grad norm 0.5) or the library's defaults; docs/presets.md gives the source of every value."""
PAPER_REWARD: str = "team"
"""The paper's training reward on both tasks: the extrinsic team reward (plus the intrinsic reward)."""
TASK_SPECIFIC: tuple[str, ...] = tuple(sorted({name for overrides in TASK_SETTINGS.values() for name in overrides}))
"""The names of the settings that depend on the task."""
OPPONENT_GRAPH_SETTINGS: tuple[str, ...] = ("lstm_dim", "opponent_summary", "relation_residual")
"""The settings that only the opponent relation graph reads: TRANSFER and the MLP build and train the same policy
whatever they are (tested), so a run of those methods recorded with other values of them stands for one with these."""


def unused_settings(method: str) -> tuple[str, ...]:
    """The names of the :class:`Settings` that ``method``'s policy never reads (:data:`OPPONENT_GRAPH_SETTINGS` for the
    methods without the opponent graph)."""
    _check_choice("method", method, METHODS)
    return () if method == "cpf-rgr" else OPPONENT_GRAPH_SETTINGS


SIDES: dict[str, tuple[str, str]] = {"predator-prey": ("predators", "prey"),
                                     "defender-attacker": ("defenders", "attackers")}
"""The two sides of each task, the team first (``envs.make_vec_env(..., learner=side)``)."""
OPPONENT_SIDE_SETTINGS: dict[str, Any] = dict(nearest_allies=None, nearest_opponents=None)
"""The opponents' side has no tuned locality of its own: every fellow opponent and every agent in view."""


@dataclass(frozen=True)
class SelfPlaySettings:
    """How ``train.py --self-play`` splits a run into turns and draws each side's opponents."""

    generations: int = 4
    """Turns per side: each trains ``--total-timesteps / generations`` env steps per turn."""
    scripted_share: float = 0.25
    """The share of games, at every reset, in which the other side plays its scripted rule rather than a snapshot
    (so that nothing learned against the rule is lost); the snapshots share the rest evenly."""


SELF_PLAY = SelfPlaySettings()


def tuned(task: str, side: str | None = None) -> Settings:
    """train.py's default settings on ``task`` for ``side`` (``None``: the team): :data:`TUNED` with the task's
    :data:`TASK_SETTINGS` for the team, with :data:`OPPONENT_SIDE_SETTINGS` for the opponents."""
    _check_choice("task", task, TASKS)
    if side is not None:
        _check_choice("side", side, SIDES[task])
    if side not in (None, SIDES[task][0]):
        return dataclasses.replace(TUNED, **OPPONENT_SIDE_SETTINGS)
    return dataclasses.replace(TUNED, **TASK_SETTINGS[task])


@dataclass(frozen=True)
class HeldThenLinear:
    """An SB3 learning-rate schedule: ``initial`` until ``decay_from`` of the budget, then linearly down to 0.

    Called with SB3's ``progress_remaining`` (1 at the start, 0 at the end), it returns
    ``initial * min(1, max(0, progress_remaining + lead) / (1 - decay_from))``.

    :param initial: the held learning rate
    :param decay_from: the fraction of the budget where the decay starts (0: from the first update)
    :param lead: one rollout as a fraction of the budget: SB3 asks for the rate after collecting a rollout, and
        this shifts its progress back to the update's start, where train.py reads it (module docstring); 0 gives
        the rate at the progress SB3 passes
    """

    initial: float
    decay_from: float = 0.5
    lead: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.decay_from < 1.0:
            raise ValueError(f"decay_from must be in [0, 1), got {self.decay_from}")

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * min(1.0, max(0.0, progress_remaining + self.lead) / (1.0 - self.decay_from))


def policy_kwargs(method: str, n_agents: int, n_opponents: int, settings: Settings = TUNED) -> dict[str, Any]:
    """The ``policy_kwargs`` of ``method`` trained on ``n_agents`` v ``n_opponents``.

    The architecture does not depend on the team size, except the slot counts of the MLP baseline and of an MLP
    value extractor (the nearest ones that the policy's locality keeps), taken from this training scenario and saved
    with the model, so a model loaded for another team size keeps its input width.

    :param method: ``"cpf-rgr"``, ``"transfer"`` or ``"mlp"``
    :param n_agents: team size ``N`` of the training scenario
    :param n_opponents: opponents ``M`` of the training scenario
    :param settings: the settings to map
    """
    _check_choice("method", method, METHODS)
    frame = {} if settings.frame == "world" else {"self_position": False}
    if method == "mlp":
        return dict(net_arch=[settings.hidden_dim, settings.hidden_dim], ally_slots=n_agents - 1,
                    opponent_slots=n_opponents, **frame)
    critic = settings.critic
    critic_slots = {}
    if critic == "mlp":
        # Landmarks (simple_tag): CPF-RGR's value function reads none, TRANSFER's every one of the space (None);
        # docs/decisions/.
        critic_slots = dict(
            critic_ally_slots=_capped(n_agents - 1, settings.nearest_allies),
            critic_opponent_slots=_capped(n_opponents, settings.nearest_opponents),
            critic_landmark_slots=0 if method == "cpf-rgr" else None,
        )
    return dict(
        **critic_slots, hidden_dim=settings.hidden_dim, lstm_dim=settings.lstm_dim, n_heads=settings.n_heads,
        n_hops=settings.n_hops, comm_range=settings.comm_range, opponent_graph=method == "cpf-rgr",
        opponent_summary=settings.opponent_summary, relation_residual=settings.relation_residual,
        nearest_allies=settings.nearest_allies, nearest_opponents=settings.nearest_opponents,
        share_features_extractor=critic == "shared",
        critic_opponent_graph=(critic == "graph" and method == "cpf-rgr") if critic in ("graph", "transfer") else None,
        critic_features="mlp" if critic == "mlp" else "graph", **frame,
    )


def env_options(settings: Settings) -> dict[str, Any]:
    """The task options that ``settings``' observation needs (``envs.make_vec_env(..., **env_options(s))``): the
    sensing range, in the ``"local"`` frame the wall distances and with ``observe="nearest"`` the table lengths;
    empty for the default observation."""
    options: dict[str, Any] = {}
    if settings.sensing_range is not None:
        options["sensing_range"] = settings.sensing_range
    if settings.frame == "local":
        options["wall_view"] = WALL_VIEW
    if settings.observe == "nearest":
        options["observed_allies"] = settings.nearest_allies
        options["observed_opponents"] = settings.nearest_opponents
    return options


def _capped(count: int, limit: int | None) -> int:
    return count if limit is None else min(count, limit)


def team_batch_size(settings: Settings, n_agents: int) -> int:
    """Minibatch size in agent rows: the rollout's ``n_envs * n_steps`` teams split into ``n_minibatches``, rounded
    up to whole teams (at least 2 rows: SB3's PPO refuses a minibatch of one, a team of one agent)."""
    teams = settings.n_envs * settings.n_steps
    return max(math.ceil(teams / settings.n_minibatches) * n_agents, 2)


def ppo_kwargs(settings: Settings, n_agents: int) -> dict[str, Any]:
    """``RGRPPO``'s keyword arguments of ``settings`` for a team of ``n_agents``, except ``learning_rate`` and
    ``policy_kwargs`` (see :attr:`Recipe.model_kwargs`)."""
    return dict(
        n_steps=settings.n_steps, batch_size=team_batch_size(settings, n_agents), n_epochs=settings.n_epochs,
        gamma=settings.gamma, gae_lambda=settings.gae_lambda, clip_range=settings.clip_range,
        ent_coef=settings.ent_coef, vf_coef=settings.vf_coef, max_grad_norm=settings.max_grad_norm,
        pred_coef=settings.pred_coef, beta=settings.beta, intrinsic_sign=settings.intrinsic_sign,
        stats_window_size=EPISODE_WINDOW * n_agents,
    )


@dataclass(frozen=True)
class Recipe:
    """What to build and how long to train for one task, method and training scenario (see :func:`get`).

    Every dictionary property returns a new dictionary, free to change.

    :param task: ``"predator-prey"`` or ``"defender-attacker"``
    :param method: ``"cpf-rgr"``, ``"transfer"`` or ``"mlp"``
    :param n_agents: team size ``N`` of the training scenario
    :param n_opponents: opponents ``M`` of the training scenario
    :param reward: the env's training reward mode (``"individual"`` or ``"team"``)
    :param env_steps: the budget in environment steps (one step of one game; ``None``: the task's,
        :data:`TASK_ENV_STEPS`)
    :param settings: the PPO, architecture and env settings (``None``: the task's, :func:`tuned`)
    """

    task: str
    method: str
    n_agents: int
    n_opponents: int
    reward: str
    env_steps: int | None = None
    settings: Settings | None = None

    def __post_init__(self) -> None:
        if self.env_steps is None:
            object.__setattr__(self, "env_steps", TASK_ENV_STEPS[self.task])
        if self.settings is None:
            object.__setattr__(self, "settings", tuned(self.task))

    @property
    def policy(self) -> str:
        """The policy to pass to ``RGRPPO``."""
        return POLICIES[self.method]

    @property
    def policy_kwargs(self) -> dict[str, Any]:
        """The policy's keyword arguments (:func:`policy_kwargs`)."""
        return policy_kwargs(self.method, self.n_agents, self.n_opponents, self.settings)

    @property
    def learning_rate(self) -> float | Callable[[float], float]:
        """The learning rate for ``model.learn(self.total_timesteps)``: a :class:`HeldThenLinear` whose lead is one
        rollout (``n_envs * n_steps / env_steps``), or a float with ``lr_schedule="constant"``."""
        s = self.settings
        if s.lr_schedule == "constant":
            return s.learning_rate
        return HeldThenLinear(s.learning_rate, s.lr_decay_from, lead=s.n_envs * s.n_steps / self.env_steps)

    @property
    def model_kwargs(self) -> dict[str, Any]:
        """Everything for ``RGRPPO(recipe.policy, venv, **recipe.model_kwargs)`` but ``seed`` and ``device``."""
        return dict(learning_rate=self.learning_rate, **ppo_kwargs(self.settings, self.n_agents),
                    policy_kwargs=self.policy_kwargs)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``envs.make_vec_env(recipe.task, **recipe.env_kwargs, seed=...)``: the games,
        the scenario, the reward mode, the episode limit, the shaping discount (the learner's ``gamma``) and the
        observation's options (:func:`env_options`)."""
        s = self.settings
        return dict(n_envs=s.n_envs, n_agents=self.n_agents, n_opponents=self.n_opponents, reward=self.reward,
                    max_cycles=s.max_cycles, shaping_gamma=s.gamma, **env_options(s))

    @property
    def total_timesteps(self) -> int:
        """The budget for ``model.learn``, which counts VecEnv rows: ``env_steps * n_agents``."""
        return self.env_steps * self.n_agents


def get(task: str, method: str = "cpf-rgr", n_agents: int | None = None, n_opponents: int | None = None, *,
        reward: str | None = None, env_steps: int | None = None, **settings: Any) -> Recipe:
    """The tuned recipe of ``method`` on ``task`` (train.py's defaults for the same options).

    :param task: ``"predator-prey"`` or ``"defender-attacker"``
    :param method: ``"cpf-rgr"`` (the full model), ``"transfer"`` (without the opponent graph) or ``"mlp"`` (the
        MLP baseline)
    :param n_agents: team size of the training scenario (``None``: the task's, :data:`DEFAULT_SIZES`)
    :param n_opponents: opponents of the training scenario (``None``: the task's)
    :param reward: the training reward mode (``None``: the task's, :data:`TASK_REWARDS`)
    :param env_steps: the budget in environment steps (``None``: the task's, :data:`TASK_ENV_STEPS`)
    :param settings: fields of :class:`Settings` to change from the task's (:func:`tuned`), e.g. ``hidden_dim=128``
    :raises ValueError: an unknown task, method, reward or setting, or a size or budget below 1
    """
    _check_choice("task", task, TASKS)
    _check_choice("method", method, METHODS)
    reward = TASK_REWARDS[task] if reward is None else reward
    _check_choice("reward", reward, ("team", "individual"))
    default_n, default_m = DEFAULT_SIZES[task]
    n_agents = default_n if n_agents is None else n_agents
    n_opponents = default_m if n_opponents is None else n_opponents
    env_steps = TASK_ENV_STEPS[task] if env_steps is None else env_steps
    for name, value in (("n_agents", n_agents), ("n_opponents", n_opponents), ("env_steps", env_steps)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    known = tuple(f.name for f in dataclasses.fields(Settings))
    unknown = sorted(set(settings) - set(known))
    if unknown:
        raise ValueError(f"unknown settings {unknown}; choose from {known}")
    return Recipe(task, method, n_agents, n_opponents, reward, env_steps, dataclasses.replace(tuned(task), **settings))
