"""Run test episodes of a team policy on a vectorised task: an exact number of episodes, many games at once,
and single rendered episodes for GIFs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from envs.render import EpisodeRenderer, Status

Act = Callable[[dict], np.ndarray | None]
"""A team policy: the VecEnv observation dict (all rows) to one discrete action per row (``None``: the rows, the
opponents' side, follow their scripted rule)."""


@dataclass
class Episodes:
    """Per-episode return, length and success (the learner's side's win) of a batch of test episodes, with how
    each game went for the task's opponents: how many were removed (``caught``) out of how many
    (``opponents``), the sum of the steps at which they were removed (``capture_steps``, 1-based), and whether
    the episode ran to its time limit (``timeouts``)."""

    returns: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray
    caught: np.ndarray | None = None
    opponents: np.ndarray | None = None
    capture_steps: np.ndarray | None = None
    timeouts: np.ndarray | None = None
    capture_times: np.ndarray | None = None
    """The step (1-based) of every removal of the counted episodes, for the time-to-capture curve."""

    def outcome_kwargs(self) -> dict[str, np.ndarray | None]:
        """The arguments of :func:`~rgr_cli.stats.summarize` beyond returns, lengths and successes."""
        return dict(caught=self.caught, opponents=self.opponents, capture_steps=self.capture_steps,
                    timeouts=self.timeouts, capture_times=self.capture_times)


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
    :param n_agents: rows per game (the learner's team size)
    :param max_steps: safety limit on vector steps (default: generous for the episode limit)
    """
    n_games = venv.num_envs // n_agents
    targets = episode_targets(n_episodes, n_games)
    counts = np.zeros(n_games, dtype=np.int64)
    # Per game in progress: opponents removed so far, and the sum of the steps at which they were.
    caught_now, steps_now, t_now = (np.zeros(n_games, dtype=np.int64) for _ in range(3))
    returns, lengths, successes, caught, opponents, capture_steps, timeouts = [], [], [], [], [], [], []
    times_now: list[list[int]] = [[] for _ in range(n_games)]  # the steps of this episode's removals, per game
    capture_times: list[int] = []
    obs = venv.reset()
    if max_steps is None:
        max_steps = 10_000 * max(1, int(targets.max(initial=0)))
    steps = 0
    while (counts < targets).any():
        if steps >= max_steps:
            raise RuntimeError(f"{n_episodes} episodes did not finish within {max_steps} steps")
        obs, _, dones, infos = venv.step(act(obs))
        steps += 1
        firsts = infos[::n_agents]
        captures = np.fromiter((info.get("captures", 0) for info in firsts), dtype=np.int64, count=n_games)
        t_now += 1
        caught_now += captures
        steps_now += captures * t_now
        for game in np.flatnonzero(captures).tolist():
            times_now[game] += [int(t_now[game])] * int(captures[game])
        for game in np.flatnonzero(dones[::n_agents]).tolist():
            info = firsts[game]
            if counts[game] < targets[game]:
                if "episode" not in info:
                    raise RuntimeError("the test VecEnv must be wrapped in VecMonitor (no 'episode' in infos)")
                returns.append(float(info["episode"]["r"]))
                lengths.append(int(info["episode"]["l"]))
                successes.append(bool(info.get("is_success", False)))
                caught.append(int(caught_now[game]))
                opponents.append(int(caught_now[game]) + int(info.get("opponents_alive", 0)))
                capture_steps.append(int(steps_now[game]))
                timeouts.append(bool(info.get("TimeLimit.truncated", False)))
                capture_times += times_now[game]
                counts[game] += 1
            caught_now[game] = steps_now[game] = t_now[game] = 0
            times_now[game] = []
    return Episodes(np.asarray(returns), np.asarray(lengths), np.asarray(successes, dtype=bool),
                    np.asarray(caught, dtype=np.int64), np.asarray(opponents, dtype=np.int64),
                    np.asarray(capture_steps, dtype=np.int64), np.asarray(timeouts, dtype=bool),
                    np.asarray(capture_times, dtype=np.int64))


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

    native = venv.unwrapped
    task = getattr(native, "task", None)
    if task is None:
        raise RuntimeError("rendering needs a native-backend VecEnv (its batched task is venv.unwrapped.task)")
    renderer = EpisodeRenderer() if renderer is None else renderer
    renderer.reset()
    obs = venv.reset()
    frames = [renderer.frame(task)]
    for _ in range(max_steps):
        moves = act(obs)
        if moves is not None:
            moves = validate_actions(moves, native.num_envs).reshape(native.n_envs, native.n_agents)
        out, _, _ = native.step_games(moves)
        obs = native.observe()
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


def scripted_rule() -> Act:
    """The opponents' side playing their scripted rule (prey repulsion, attackers' velocity obstacles)."""
    return lambda obs: None


def greedy_policy(task: str) -> Act:
    """The greedy scripted reference team."""
    from envs import scripted

    return lambda obs: scripted.greedy_actions(obs, task)


def model_policy(model, deterministic: bool = True) -> Act:
    """A trained SB3 model as a team policy."""
    return lambda obs: model.predict(obs, deterministic=deterministic)[0]
