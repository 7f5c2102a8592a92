"""How large the features that reach the action head are in a new model, per method.

Not a test. Builds train.py's model for predator-prey 5v2 (``rgr_cli.model.build_model`` from ``TrainArgs``), plays
10 random steps in 64 seeded games, and prints the per-feature standard deviation over the agent rows (the mean over
the features) of the policy extractor's output and of the action head's hidden layer; for CPF-RGR and TRANSFER also
of the two halves ``m`` and ``h^c``. Under Adam a layer's step moves its output in proportion to its input's scale,
so small features mean a slow start (docs/decisions/0036-early-learning-levers-at-a-five-minute-budget.md).

    python studies/feature_scale.py --methods cpf-rgr mlp
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch as th

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rgr_cli.config import Scenario, TrainArgs, reward_of  # noqa: E402
from rgr_cli.model import build_model, make_env  # noqa: E402


def feature_scales(method: str, seed: int = 0) -> dict[str, float]:
    """``{name: mean per-feature std over the agent rows}`` of a fresh model of ``method`` at predator-prey 5v2."""
    args = TrainArgs(method=method, seed=seed)
    scenario = Scenario(5, 2)
    env = make_env(args.task, scenario, 64, seed, args.max_cycles, reward=reward_of(args), gamma=args.gamma)
    policy = build_model(args, env, scenario, seed, "cpu").policy
    rng = np.random.default_rng(seed)
    obs = env.reset()
    for _ in range(10):
        obs, *_ = env.step(rng.integers(env.action_space.n, size=env.num_envs))
    env.close()
    tensors, _ = policy.obs_to_tensor(obs)
    with th.no_grad():
        features = policy.pi_features_extractor(tensors)
        hidden = policy.mlp_extractor.forward_actor(features)
    scales = {"extractor output": float(features.std(0).mean()),
              "action head's hidden layer": float(hidden.std(0).mean())}
    if method != "mlp":
        half = features.shape[1] // 2
        scales["m"] = float(features[:, :half].std(0).mean())
        scales["h^c"] = float(features[:, half:].std(0).mean())
    return scales


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=["cpf-rgr", "mlp"], choices=("cpf-rgr", "transfer", "mlp"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    for method in args.methods:
        scales = feature_scales(method, args.seed)
        print(f"{method}: " + ", ".join(f"{name} {value:.4f}" for name, value in scales.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
