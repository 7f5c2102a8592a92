"""Test episodes of trained policies and of the reference teams, summarised per scenario."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from .config import METHOD_LABELS, Scenario
from .model import load_for_eval, make_env
from .rollout import greedy_policy, model_policy, random_policy, run_episodes, scripted_rule
from .runs import PolicyRef
from .stats import Summary, summarize

REFERENCES = ("greedy", "random")
"""The reference teams beside a policy of the task's team."""
OPPONENT_REFERENCES = ("scripted", "random")
"""The references beside a policy of the opponents' side: their scripted rule and random moves."""


def generalization_scenarios(trained: Scenario) -> list[Scenario]:
    """The paper's Table III / Fig. 4 sweep around a training scenario: the same team against 2 fewer to 2
    more opponents, and one agent fewer / more against the trained number of opponents."""
    n, m = trained.n_agents, trained.n_opponents
    scenarios = [Scenario(n, k) for k in range(max(1, m - 2), m + 3)]
    scenarios += [Scenario(k, m) for k in (n - 1, n + 1) if k >= 1]
    return list(dict.fromkeys(scenarios))


def evaluate(
    task: str,
    scenarios: Sequence[Scenario],
    policies: Sequence[PolicyRef],
    references: Sequence[str],
    episodes: int,
    n_envs: int,
    seed: int,
    max_cycles: int,
    deterministic: bool = True,
    device: str = "cpu",
    on_result: Callable[[Summary], None] | None = None,
    learner: str | None = None,
    opponent_policy=None,
    env_options: dict | None = None,
) -> list[Summary]:
    """Play ``episodes`` test episodes of every policy and reference team on every scenario.

    All policies see the same seeded episodes of a scenario (same initial states for the same seed). With
    ``learner`` the opponents' side, the policies and references play that side (its SR is its own wins) against
    ``opponent_policy`` (``None``: the team's greedy pursuit). ``env_options`` (the arena's density, the sensing
    range) hold for every game; a policy's own observation options (:attr:`PolicyRef.env_options`) fill in the rest.
    """
    from sb3_rgr import layout

    summaries = []
    n_envs = max(1, min(n_envs, episodes))
    for scenario in scenarios:
        entries = [(p.label, p.method, p) for p in policies] + [(METHOD_LABELS[r], r, None) for r in references]
        for label, method, ref in entries:
            options = {**(ref.env_options if ref is not None else {}), **(env_options or {})}
            env = make_env(task, scenario, n_envs, seed, max_cycles, learner=learner, opponent_policy=opponent_policy,
                           **options)
            if ref is not None and ref.model_path.suffix == ".onnx":
                from sb3_rgr.onnx_player import OnnxPolicy

                act = OnnxPolicy(ref.model_path)  # deterministic: the graph returns the most likely action
            elif ref is not None:
                act = model_policy(load_for_eval(ref.model_path, env, device), deterministic)
            elif method == "greedy":
                act = greedy_policy(task)
            elif method == "scripted":
                act = scripted_rule()
            else:
                act = random_policy(env.num_envs, seed)
            result = run_episodes(env, act, episodes, layout.team_size(env.observation_space))
            env.close()
            summary = summarize(label, method, task, str(scenario), result.returns, result.lengths,
                                result.successes, trained_on=str(ref.trained_on) if ref else "",
                                **result.outcome_kwargs())
            summaries.append(summary)
            if on_result is not None:
                on_result(summary)
    return summaries
