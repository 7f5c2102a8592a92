"""Which part of the observation breaks a world-frame policy in an arena that grows with the team.

Not a test. A trained world-frame predator-prey policy plays the same seeded test episodes (seed 10000) at 5v2's
density (``density=1``: the arena grows with the teams, the limit with its side) with its self row's position
passed as the env gives it (``raw``), scaled into the 4 x 4 arena's range (``scaled``: times ``2 / a``) or
clipped to it (``clipped``), beside the greedy team. Prints SR % [95% CI] and the catch rate per scenario and
form, and the machine.

    python studies/position_probe.py models/predator-prey_cpf-rgr_15v5.zip --scenarios 20v8 50v20 --episodes 100
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from rgr_cli.config import Scenario  # noqa: E402
from rgr_cli.model import load_for_eval, make_env  # noqa: E402
from rgr_cli.rollout import greedy_policy, run_episodes  # noqa: E402
from rgr_cli.stats import summarize  # noqa: E402
from rgr_cli.tables import fmt_caught, fmt_sr  # noqa: E402

FORMS = ("raw", "scaled", "clipped")


def position_form(form: str, half_size: float):
    """The self rows' positions as ``form`` gives them to the policy, for an arena of half-size ``half_size``."""
    from sb3_rgr import layout

    def transform(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if form == "raw":
            return obs
        own = obs[layout.SELF].copy()
        own[:, :2] = own[:, :2] * (2.0 / half_size) if form == "scaled" else np.clip(own[:, :2], -2.0, 2.0)
        return {**obs, layout.SELF: own}

    return transform


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="a world-frame predator-prey model file")
    parser.add_argument("--scenarios", nargs="+", default=["20v8", "50v20"])
    parser.add_argument("--forms", nargs="+", choices=FORMS, default=list(FORMS))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--n-envs", type=int, default=50)
    args = parser.parse_args(argv)

    import torch as th

    from envs.config import density_arena

    th.set_num_threads(1)
    rows = []
    for text in args.scenarios:
        scenario = Scenario.parse(text)
        half_size, limit = density_arena(scenario.n_agents, scenario.n_opponents, 1.0)
        env = make_env("predator-prey", scenario, args.n_envs, 10_000, 50, density=1.0)
        model = load_for_eval(Path(args.model), env, "cpu")
        players = [(f"{Path(args.model).name} ({form})", form) for form in args.forms] + [("greedy", None)]
        for label, form in players:
            env = make_env("predator-prey", scenario, args.n_envs, 10_000, 50, density=1.0)
            if form is None:
                act = greedy_policy("predator-prey")
            else:
                transform = position_form(form, half_size)
                act = (lambda t, m: lambda obs: m.predict(t(obs), deterministic=True)[0])(transform, model)
            result = run_episodes(env, act, args.episodes, scenario.n_agents)
            s = summarize(label, "", "predator-prey", text, result.returns, result.lengths, result.successes,
                          **result.outcome_kwargs())
            rows.append(f"| {text} (a = {half_size:.1f}, limit {limit}) | {label} | {fmt_sr(s)} | {fmt_caught(s)} |")
            print(rows[-1], flush=True)
    print(f"\n{describe()}, {args.episodes} episodes per cell, test seed 10000\n")
    print("\n".join(["| scenario | policy (position form) | SR % [95% CI] | caught % |", "|---|---|---|---|", *rows]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
