"""The environments and models of both scripts: one ``envs.make_vec_env`` call and one ``RGRPPO`` builder."""

from __future__ import annotations

from pathlib import Path

from sb3_rgr import recipes

from .config import (
    Scenario,
    TrainArgs,
    init_model_path,
    learner_scenario,
    parse_opponent_pool,
    parse_scenarios,
    settings_of,
    stage_mixes,
    stages_of,
)
from .errors import CLIError

EPISODE_WINDOW = recipes.EPISODE_WINDOW
"""Episodes in the rolling success rate / return / length that training logs."""


def make_env(task: str, scenario: Scenario, n_envs: int, seed: int, max_cycles: int, backend: str = "native",
             render_mode: str | None = None, reward: str = "team", gamma: float = 0.99, learner: str | None = None,
             opponent_policy=None, **options):
    """The VecEnv of ``n_envs`` games of ``scenario`` (team v opponents), one row per agent of the side
    ``learner`` (``None``: the team), wrapped in VecMonitor.

    :param reward: the task's reward mode (``team`` / ``individual``)
    :param gamma: the discount of the individual mode's potential-based shaping (the learner's)
    :param learner: the side of the rows (``envs.make_vec_env``)
    :param opponent_policy: plays the other side (``None``: its scripted rule)
    :param options: further task options (:func:`~rgr_cli.config.env_options`: the arena's density, the
        observation's options)
    """
    import envs

    try:
        return envs.make_vec_env(
            task, n_envs, n_agents=scenario.n_agents, n_opponents=scenario.n_opponents, seed=seed,
            backend=backend, render_mode=render_mode, max_cycles=max_cycles, reward=reward, shaping_gamma=gamma,
            learner=learner, opponent_policy=opponent_policy, **options,
        )
    except ValueError as exc:
        raise CLIError(f"cannot build {task} {scenario}: {exc}") from None


_FROZEN: dict[tuple[str, str], object] = {}


def frozen_policy(path: str | Path, device: str = "cpu"):
    """The :class:`~sb3_rgr.frozen.FrozenPolicy` of a model file, loaded once per process."""
    from sb3_rgr.frozen import FrozenPolicy

    key = (str(path), device)
    if key not in _FROZEN:
        try:
            _FROZEN[key] = FrozenPolicy(path, device=device)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CLIError(f"cannot load {path}: {exc}") from None
    return _FROZEN[key]


def side_kwargs(args: TrainArgs, seed: int = 0) -> dict:
    """:func:`make_env`'s side options of a run: the side that learns and, with ``--opponent-policy``, the frozen
    policy of the other side (a run folder resolved to its model file), or the pool of them, whose draws ``seed``
    seeds."""
    opponent = None
    if args.opponent_policy is not None:
        from envs import OpponentPool

        from .runs import resolve_policy

        members = parse_opponent_pool(args.opponent_policy)
        policies = [None if target is None else frozen_policy(resolve_policy(target, task=args.task).model_path)
                    for target, _ in members]
        if len(members) == 1 and policies[0] is not None:
            opponent = policies[0]
        else:
            opponent = OpponentPool(policies, [share for _, share in members], seed=seed)
    return dict(learner=args.learn, opponent_policy=opponent)


POLICIES = recipes.POLICIES


SLOT_KWARGS = ("ally_slots", "opponent_slots", "critic_ally_slots", "critic_opponent_slots")
"""The policy kwargs that fix an input width to the team size a model was first built for."""
GROWING_SLOTS = ("critic_ally_slots", "critic_opponent_slots")
"""The slot kwargs that grow with a curriculum's stages: an MLP value function's (the MLP baseline's policy keeps its
first slots, so its view on every size is the one it first trained with)."""


def policy_kwargs(args: TrainArgs, stage: int = 0) -> dict:
    """The size-independent architecture of the method (what ``load_into`` needs to match) in curriculum stage
    ``stage`` (0-based). The slot counts of the MLP, and of an MLP value extractor, come from the first stage
    (:func:`sb3_rgr.recipes.policy_kwargs`), or from the ``--init-from`` model, which was built for its own first
    stage; an MLP value extractor's then grow to the widest scenario of the stages up to ``stage`` (``load_into``
    widens the last stage's weights)."""
    first = learner_scenario(args, stages_of(args)[0])
    settings = settings_of(args)
    kwargs = recipes.policy_kwargs(args.method, first.n_agents, first.n_opponents, settings)
    init = init_model_path(args)
    if init is not None:
        from sb3_rgr.transfer import saved_policy_kwargs

        saved = saved_policy_kwargs(init)
        kwargs.update({k: saved[k] for k in SLOT_KWARGS if k in kwargs and k in saved})
    per_rank = parse_scenarios(args.rank_scenarios)
    for mix in stage_mixes(args)[: stage + 1]:
        for scenario in (learner_scenario(args, s) for s in (*mix, *per_rank)):
            wider = recipes.policy_kwargs(args.method, scenario.n_agents, scenario.n_opponents, settings)
            kwargs.update({k: max(kwargs[k], wider[k]) for k in GROWING_SLOTS if k in kwargs})
    return kwargs


def batch_size(args: TrainArgs, n_agents: int) -> int:
    """Minibatch size in agent rows: the rollout's teams split into ``n_minibatches``, rounded up."""
    return recipes.team_batch_size(settings_of(args), n_agents)


def resolve_device(device: str) -> str:
    import torch as th

    if device == "cuda" and not th.cuda.is_available():
        raise CLIError("--device cuda was asked for but torch sees no CUDA device")
    if device == "auto":
        return "cuda" if th.cuda.is_available() else "cpu"
    return device


def build_model(args: TrainArgs, env, scenario: Scenario, seed: int, device: str, stage: int = 0):
    """A fresh RGRPPO for ``env`` with the run's PPO and architecture options in curriculum stage ``stage``."""
    from sb3_rgr import RGRPPO

    # The recipe's PPO settings for this stage's team (SB3's episode windows count rows: N per episode); the learning
    # rate is set per update by the trainer (config.learning_rate_at), the slot counts from policy_kwargs.
    return RGRPPO(
        POLICIES[args.method], env, learning_rate=args.learning_rate,
        **recipes.ppo_kwargs(settings_of(args), learner_scenario(args, scenario).n_agents),
        policy_kwargs=policy_kwargs(args, stage), seed=seed, device=device, verbose=0,
    )


def resize_rollout(model, n_steps: int) -> None:
    """Give ``model`` a rollout buffer of ``n_steps`` steps (the short last rollout of an exact budget)."""
    if n_steps == model.n_steps:
        return
    model.n_steps = n_steps
    model.rollout_buffer = model.rollout_buffer_class(
        n_steps, model.observation_space, model.action_space, device=model.device, gamma=model.gamma,
        gae_lambda=model.gae_lambda, n_envs=model.n_envs, **model.rollout_buffer_kwargs,
    )


def load_for_eval(path: Path, env, device: str):
    """The policy saved in ``path`` in a model built for ``env``'s team size (size-agnostic load)."""
    from sb3_rgr import RGRPPO

    # The rollout buffer is never filled; SB3 only insists on more than one row (one game of one agent is one).
    n_steps = 1 if env.num_envs > 1 else 2
    try:
        return RGRPPO.load_for_env(path, env, n_steps=n_steps, batch_size=n_steps * env.num_envs, device=device)
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CLIError(f"cannot load {path}: {exc}") from None


def graph_env_options(options: dict) -> dict:
    """The task options of the games an ONNX graph plays: the run's, but every entity observed (the graph takes whole
    tables, and a locality inside it keeps the nearest entities as the env's ``observed_*`` options would)."""
    return {k: v for k, v in options.items() if k not in ("observed_allies", "observed_opponents")}


def export_onnx(ref, path: str | Path) -> Path:
    """Write the policy of ``ref`` (a :class:`~rgr_cli.runs.PolicyRef`) as an ONNX graph that plays any team size
    (:func:`sb3_rgr.export.export_onnx`), with what a player needs to know in its metadata: the task, the side, the
    method, the training scenario, the episode limit and the games' task options."""
    import json

    from sb3_rgr import RGRPPO
    from sb3_rgr.export import export_onnx as export

    try:
        model = RGRPPO.load(ref.model_path, device="cpu")
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CLIError(f"cannot load {ref.model_path}: {exc}") from None
    metadata = {"task": ref.task, "side": ref.side or recipes.SIDES[ref.task][0],
                "plays_team": str(ref.plays_team).lower(), "method": ref.method, "trained_on": str(ref.trained_on),
                "max_cycles": str(ref.max_cycles), "env_options": json.dumps(graph_env_options(ref.env_options))}
    return export(model, path, metadata)
