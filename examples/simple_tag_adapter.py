"""Train RGRPPO on mpe2's simple_tag through the flat-observation adapter (``simple_tag_v4`` on mpe2 1.2,
``simple_tag_v3`` on mpe2 1.1, whichever is installed: :func:`sb3_rgr.adapters.simple_tag_module`).

The adversaries are the learning team; the good agents flee by a scripted rule inside the adapter
(or move at random). The obstacles are the layout's landmarks, which the policy reads; ``--no-landmarks``
drops them from the observation (the same world, the comparable run without landmarks). SuperSuit turns the
adapter into an SB3 VecEnv, exactly as for any PettingZoo parallel env that follows (or is adapted to) the
entity layout.

    python examples/simple_tag_adapter.py --total-timesteps 200000
    python examples/simple_tag_adapter.py --total-timesteps 200000 --no-landmarks
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch as th
import tyro

from sb3_rgr.adapters import FlatLayoutAdapter, simple_tag_adapter, supersuit_vec_env
from sb3_rgr.rgr_ppo import RGRPPO


@dataclass
class Args:
    seed: int = 0
    """seed of the model and the env copies"""
    n_envs: int = 16
    """copies of simple_tag (each gives one VecEnv row per adversary)"""
    num_adversaries: int = 3
    """adversaries: the learning team"""
    num_good: int = 1
    """good agents: the scripted opponents"""
    num_obstacles: int = 2
    """obstacles: the landmarks of the entity layout (static entities, one row each)"""
    landmarks: bool = True
    """observe the obstacles as the landmark table (--no-landmarks drops them: the run without landmarks)"""
    max_cycles: int = 25
    """episode length"""
    prey: str = "flee"
    """good-agent policy inside the adapter: 'flee' or 'random'"""
    opponent_graph: bool = True
    """CPF-RGR (True) or the TRANSFER baseline (False)"""
    total_timesteps: int = 200_000
    """agent-steps of training"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    n_steps: int = 50
    """rollout steps per update"""
    eval_episodes: int = 64
    """episodes of the final evaluation"""
    save_dir: str = "runs"
    """where the model zip goes"""


def make_adapter(args: Args) -> FlatLayoutAdapter:
    return simple_tag_adapter(args.num_good, args.num_adversaries, args.num_obstacles, args.max_cycles, args.prey,
                              landmarks=args.landmarks)


def evaluate(model: RGRPPO | None, args: Args, seed: int) -> float:
    """Mean episode return of the team (deterministic policy, or uniformly random when ``model`` is None)."""
    env = supersuit_vec_env(make_adapter(args), n_envs=16, seed=seed)
    rng = np.random.default_rng(seed)
    obs, returns = env.reset(), []
    n = args.num_adversaries
    while len(returns) < args.eval_episodes:
        if model is None:
            actions = rng.integers(5, size=env.num_envs)
        else:
            actions = model.predict(obs, deterministic=True)[0]
        obs, _, _, infos = env.step(actions)
        returns += [infos[i]["episode"]["r"] for i in range(0, len(infos), n) if "episode" in infos[i]]
    return float(np.mean(returns))


def main(args: Args) -> None:
    th.set_num_threads(1)
    method = "cpf-rgr" if args.opponent_graph else "transfer"
    landmarks = "landmarks" if args.landmarks and args.num_obstacles else "no-landmarks"
    run_name = f"simple-tag__{method}__{landmarks}__{args.seed}__{int(time.time())}"
    env = supersuit_vec_env(make_adapter(args), n_envs=args.n_envs)
    model = RGRPPO(
        "RGRPolicy", env, learning_rate=args.learning_rate, n_steps=args.n_steps, seed=args.seed, verbose=1,
        policy_kwargs=dict(opponent_graph=args.opponent_graph),
    )
    model.learn(args.total_timesteps)
    os.makedirs(args.save_dir, exist_ok=True)
    model.save(os.path.join(args.save_dir, f"{run_name}.zip"))
    print(f"{run_name}: trained team return {evaluate(model, args, 1000):.2f}, "
          f"random team {evaluate(None, args, 1000):.2f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
