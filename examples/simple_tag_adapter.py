"""Train RGRPPO on mpe2's simple_tag through the flat-observation adapter (``simple_tag_v4`` on mpe2 1.2,
``simple_tag_v3`` on mpe2 1.1, whichever is installed: :func:`sb3_rgr.adapters.simple_tag_module`).

The adversaries are the learning team; the good agents flee by a scripted rule inside the adapter
(or move at random). SuperSuit turns the adapter into an SB3 VecEnv, exactly as for any PettingZoo
parallel env that follows (or is adapted to) the entity layout.

    python examples/simple_tag_adapter.py --total-timesteps 200000
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch as th
import tyro

from sb3_rgr.adapters import simple_tag_adapter, supersuit_vec_env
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
    """obstacles (the entity layout has no slot for them: they are dropped from the observation)"""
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


def evaluate(model: RGRPPO | None, args: Args, seed: int) -> float:
    """Mean episode return of the team (deterministic policy, or uniformly random when ``model`` is None)."""
    env = supersuit_vec_env(
        simple_tag_adapter(args.num_good, args.num_adversaries, args.num_obstacles, args.max_cycles, args.prey),
        n_envs=16, seed=seed,
    )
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
    run_name = f"simple-tag__{method}__{args.seed}__{int(time.time())}"
    adapter = simple_tag_adapter(args.num_good, args.num_adversaries, args.num_obstacles, args.max_cycles, args.prey)
    env = supersuit_vec_env(adapter, n_envs=args.n_envs)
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
