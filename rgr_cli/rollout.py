"""Run test episodes of a team policy on a vectorised task: an exact number of episodes, many games at once,
and single rendered episodes for GIFs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from envs.render import EpisodeRenderer, Status

Act = Callable[[dict], np.ndarray]
"""A team policy: the VecEnv observation dict (all rows) to one discrete action per row."""


@dataclass
class Episodes:
    """Per-episode team return, length and success of a batch of test episodes."""

    returns: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray


def episode_targets(n_episodes: int, n_games: int) -> np.ndarray:
    """How many episodes each game contributes: ``n_episodes`` split as evenly as possible.

    Fixing the count per game up front (as SB3's ``evaluate_policy`` does) keeps short episodes from being
    over-represented, which taking the first ``n_episodes`` to finish would do.
    """
    return np.array([(n_episodes + g) // n_games for g in range(n_games)], dtype=np.int64)


def run_episodes(venv, act: Act, n_episodes: int, n_agents: int, max_steps: int | None = None) -> Episodes:
    """Play exactly ``n_episodes`` complete episodes and return their metrics.

    :param venv: a VecMonitor-wrapped VecEnv with team-contiguous rows (``n_agents`` per game)
    :param act: the team policy
    :param n_episodes: episodes to count (games beyond their share keep stepping but are not counted)
    :param n_agents: team size ``N``
    :param max_steps: safety limit on vector steps (default: generous for the episode limit)
    """
    n_games = venv.num_envs // n_agents
    targets = episode_targets(n_episodes, n_games)
    counts = np.zeros(n_games, dtype=np.int64)
    returns, lengths, successes = [], [], []
    obs = venv.reset()
    if max_steps is None:
        max_steps = 10_000 * max(1, int(targets.max(initial=0)))
    steps = 0
    while (counts < targets).any():
        if steps >= max_steps:
            raise RuntimeError(f"{n_episodes} episodes did not finish within {max_steps} steps")
        obs, _, dones, infos = venv.step(act(obs))
        steps += 1
        for game in np.flatnonzero(dones[::n_agents]).tolist():
            if counts[game] >= targets[game]:
                continue
            info = infos[game * n_agents]
            if "episode" not in info:
                raise RuntimeError("the test VecEnv must be wrapped in VecMonitor (no 'episode' in infos)")
            returns.append(float(info["episode"]["r"]))
            lengths.append(int(info["episode"]["l"]))
            successes.append(bool(info.get("is_success", False)))
            counts[game] += 1
    return Episodes(np.asarray(returns), np.asarray(lengths), np.asarray(successes, dtype=bool))


def render_episode(venv, act: Act, renderer: EpisodeRenderer | None = None,
                   max_steps: int = 10_000) -> list[np.ndarray]:
    """Frames of one episode of game 0, from its first state to its last.

    The game is stepped on the VecEnv's batched task rather than through ``venv.step``: the VecEnv resets a game
    inside the step that ends it, which would lose the last state (the final capture, or the attacker at the base).

    :param venv: a native-backend VecEnv (``venv.unwrapped.task`` is the batched task); ``reset()`` seeds it
    :param act: the team policy
    :param renderer: draws the frames (default: an :class:`~envs.render.EpisodeRenderer` without a label); it is
        reset first
    :param max_steps: safety limit, for tasks built without an episode limit
    """
    from envs.actions import validate_actions
    from envs.render import EpisodeRenderer

    task = getattr(venv.unwrapped, "task", None)
    if task is None:
        raise RuntimeError("rendering needs a native-backend VecEnv (its batched task is venv.unwrapped.task)")
    renderer = EpisodeRenderer() if renderer is None else renderer
    renderer.reset()
    obs = venv.reset()
    frames = [renderer.frame(task)]
    for _ in range(max_steps):
        actions = validate_actions(act(obs), task.n_envs * task.n_agents).reshape(task.n_envs, task.n_agents)
        out = task.step(actions)
        obs = task.observe()
        status = _status(out)
        frames.append(renderer.frame(task, status=status))
        if status is not None:
            break
    return frames


def _status(step: dict[str, np.ndarray]) -> Status | None:
    """How game 0 ended in this step of :meth:`envs.core.BatchedTask.step`, or ``None`` while it goes on."""
    if step["success"][0]:
        return "success"
    if step["failure"][0]:
        return "failure"
    return "timeout" if step["truncated"][0] else None


def random_policy(n_rows: int, seed: int) -> Act:
    """The random reference team."""
    from envs import scripted

    rng = np.random.default_rng(seed)
    return lambda obs: scripted.random_actions(n_rows, rng)


def greedy_policy(task: str) -> Act:
    """The greedy scripted reference team."""
    from envs import scripted

    return lambda obs: scripted.greedy_actions(obs, task)


def model_policy(model, deterministic: bool = True) -> Act:
    """A trained SB3 model as a team policy."""
    return lambda obs: model.predict(obs, deterministic=deterministic)[0]
