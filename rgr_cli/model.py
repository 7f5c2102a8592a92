"""The environments and models of both scripts: one ``envs.make_vec_env`` call and one ``RGRPPO`` builder."""

from __future__ import annotations

import math
from pathlib import Path

from .config import Scenario, TrainArgs, stages_of
from .errors import CLIError

EPISODE_WINDOW = 100
"""Episodes in the rolling success rate / return / length that training logs."""


def make_env(task: str, scenario: Scenario, n_envs: int, seed: int, max_cycles: int, backend: str = "native",
             render_mode: str | None = None, reward: str = "team", gamma: float = 0.99, clock: bool = False):
    """The team VecEnv of ``n_envs`` games (``n_envs * N`` rows), wrapped in VecMonitor.

    :param reward: the task's reward mode (``team`` / ``individual``)
    :param gamma: the discount of the individual mode's potential-based shaping (the learner's)
    :param clock: time-aware episodes (the self row's time-left column; the limit terminates)
    """
    import envs

    try:
        return envs.make_vec_env(
            task, n_envs, n_agents=scenario.n_agents, n_opponents=scenario.n_opponents, seed=seed,
            backend=backend, render_mode=render_mode, max_cycles=max_cycles, reward=reward, shaping_gamma=gamma,
            clock=clock,
        )
    except ValueError as exc:
        raise CLIError(f"cannot build {task} {scenario}: {exc}") from None


POLICIES = {"cpf-rgr": "RGRPolicy", "transfer": "RGRPolicy", "mlp": "EntityMLPPolicy"}


def _capped(count: int, limit: int | None) -> int:
    return count if limit is None else min(count, limit)


def policy_kwargs(args: TrainArgs, first_stage: Scenario) -> dict:
    """The size-independent architecture of the method (what ``load_into`` needs to match); the slot counts of
    the MLP, and of an MLP value extractor, come from the first stage."""
    if args.method == "mlp":
        return dict(net_arch=[args.hidden_dim, args.hidden_dim], ally_slots=first_stage.n_agents - 1,
                    opponent_slots=first_stage.n_opponents)
    own_critic = None if args.share_extractor else args.critic
    graph_critic = own_critic in ("graph", "transfer")
    critic_slots = {}
    if own_critic == "mlp":
        # The value function sees what the policy's locality keeps (the nearest ones), no more.
        critic_slots = dict(
            critic_ally_slots=_capped(first_stage.n_agents - 1, args.nearest_allies),
            critic_opponent_slots=_capped(first_stage.n_opponents, args.nearest_opponents),
        )
    return dict(
        **critic_slots, hidden_dim=args.hidden_dim, lstm_dim=args.lstm_dim, n_heads=args.n_heads, n_hops=args.n_hops,
        comm_range=args.comm_range, opponent_graph=args.method == "cpf-rgr", opponent_summary=args.opponent_summary,
        relation_residual=args.relation_residual, nearest_allies=args.nearest_allies,
        nearest_opponents=args.nearest_opponents,
        share_features_extractor=args.share_extractor,
        critic_opponent_graph=(own_critic == "graph" and args.method == "cpf-rgr") if graph_critic else None,
        critic_features="mlp" if own_critic == "mlp" else "graph",
    )


def batch_size(args: TrainArgs, n_agents: int) -> int:
    """Minibatch size in agent rows: the rollout's teams split into ``n_minibatches``, rounded up."""
    teams = args.n_envs * args.n_steps
    # SB3's PPO refuses a minibatch of one row: one team of one agent.
    return max(math.ceil(teams / args.n_minibatches) * n_agents, 2)


def resolve_device(device: str) -> str:
    import torch as th

    if device == "cuda" and not th.cuda.is_available():
        raise CLIError("--device cuda was asked for but torch sees no CUDA device")
    if device == "auto":
        return "cuda" if th.cuda.is_available() else "cpu"
    return device


def build_model(args: TrainArgs, env, scenario: Scenario, seed: int, device: str):
    """A fresh RGRPPO for ``env`` with the run's PPO and architecture options."""
    from sb3_rgr import RGRPPO

    return RGRPPO(
        POLICIES[args.method], env, learning_rate=args.learning_rate, n_steps=args.n_steps,
        batch_size=batch_size(args, scenario.n_agents), n_epochs=args.n_epochs, gamma=args.gamma,
        gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef, vf_coef=args.vf_coef,
        max_grad_norm=args.max_grad_norm, pred_coef=args.pred_coef, beta=args.beta,
        intrinsic_sign=args.intrinsic_sign, policy_kwargs=policy_kwargs(args, stages_of(args)[0]), seed=seed,
        device=device, verbose=0,
        # SB3 fills its episode windows per VecEnv row; N rows per episode make this a 100-episode window.
        stats_window_size=EPISODE_WINDOW * scenario.n_agents,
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
