"""Readable episode frames: arena, trails, removed-opponent markers, caption and legend; side-by-side GIFs from
the API and from evaluate.py --render; the trainer's GIFs."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

import envs
from envs import render
from envs.render import EpisodeRenderer, render_frame
from envs.tasks import get_task, make_config
from rgr_cli.config import Scenario
from rgr_cli.media import record_episode_gif, side_by_side
from rgr_cli.model import make_env
from rgr_cli.rollout import greedy_policy, random_policy, render_episode

TINY = ["--total-timesteps", "64", "--n-envs", "4", "--n-steps", "8", "--hidden-dim", "16", "--n-hops", "1",
        "--n-minibatches", "2", "--max-cycles", "8", "--eval-episodes", "0", "--no-progress", "--workers", "1"]


def _task(name: str = "predator-prey", seed: int = 0, **options):
    task = get_task(name).task_cls(make_config(name, **options), 1)
    task.seed(0, seed)
    task.reset([0])
    return task


def _arena(renderer: EpisodeRenderer, frame: np.ndarray) -> np.ndarray:
    return frame[renderer.caption_height: renderer.caption_height + renderer.size]


def _has_colour(pixels: np.ndarray, colours: np.ndarray) -> bool:
    return bool((pixels.reshape(-1, 1, 3) == np.asarray(colours).reshape(1, -1, 3)).all(axis=-1).any())


def _trail_shades(colour) -> np.ndarray:
    return render._fade(colour, np.linspace(*render._TRAIL_FADE, 11))


@pytest.mark.parametrize("task_name", ["predator-prey", "defender-attacker"])
def test_frames_are_512_wide_rgb(task_name):
    task = _task(task_name)
    renderer = EpisodeRenderer("CPF-RGR")
    frame = renderer.frame(task)
    assert frame.dtype == np.uint8 and frame.shape == (renderer.height, 512, 3)
    assert renderer.height == renderer.caption_height + 512 + renderer.legend_height
    plain = render_frame(task)
    assert plain.shape == (512, 512, 3) and plain.dtype == np.uint8
    assert EpisodeRenderer(size=256).frame(task).shape[1] == 256
    base = render._BASE
    assert _has_colour(plain, [base]) == (task_name == "defender-attacker"), "the base is drawn where there is one"


def test_caption_text_is_drawn_in_the_caption_band():
    task = _task()
    blank, labelled = EpisodeRenderer(""), EpisodeRenderer("CPF-RGR")
    a, b = blank.frame(task), labelled.frame(task)
    band = slice(0, blank.caption_height)
    assert (a[band] != b[band]).any(), "the label changes the caption band"
    assert (_arena(blank, a) == _arena(labelled, b)).all(), "and nothing in the arena"
    ended = EpisodeRenderer("").frame(task, status="success")
    assert (ended[band] != a[band]).any(), "the outcome of the episode is written on its last frame"
    noted = EpisodeRenderer("", note="seed 7")
    assert noted.caption_height > blank.caption_height, "a note gets its own caption line"
    legend = slice(blank.caption_height + blank.size, blank.height)
    assert len(np.unique(a[legend].reshape(-1, 3), axis=0)) > 10, "the legend is drawn"


def test_trails_appear_after_a_few_steps():
    task = _task()
    renderer = EpisodeRenderer("")
    shades = np.concatenate([_trail_shades(render._AGENT), _trail_shades(render._OPPONENT)])
    first = renderer.frame(task)
    assert not _has_colour(_arena(renderer, first), shades), "no trail before the first step"
    for _ in range(6):
        task.step(np.full((1, task.n_agents), 1))
        frame = renderer.frame(task)
    assert _has_colour(_arena(renderer, frame), _trail_shades(render._AGENT)), "agents leave a trail"
    renderer.reset()
    assert not _has_colour(_arena(renderer, renderer.frame(task)), shades), "reset() forgets the trails"


def test_a_captured_opponent_is_marked_where_it_fell():
    task = _task()
    marker = render._fade(render._OPPONENT, render._REMOVED_FADE)
    renderer = EpisodeRenderer("")
    assert not _has_colour(_arena(renderer, renderer.frame(task)), [marker])
    task.opp_pos[0, 0] = task.agent_pos[0, 0]
    out = task.step(np.zeros((1, task.n_agents), dtype=np.int64))
    assert out["captures"][0] == 1 and not task.alive[0, 0]
    task.agent_pos[0, 0] += 0.5  # out of the way of the marker
    arena = _arena(renderer, renderer.frame(task))
    half = task.config.arena_half_size
    x, y = renderer.size / (2 * half) * (task.opp_pos[0, 0] * [1, -1] + half)
    near = arena[max(int(y) - 12, 0): int(y) + 12, max(int(x) - 12, 0): int(x) + 12]
    assert _has_colour(near, [marker]), "a faded cross where the opponent was caught"
    assert _has_colour(render_frame(task), [marker]), "the environments' own frames mark it too"


def test_render_episode_ends_on_the_last_state():
    venv = make_env("predator-prey", Scenario(3, 2), 1, seed=3, max_cycles=6)
    frames = render_episode(venv, random_policy(3, 0), EpisodeRenderer("Random"))
    task = venv.unwrapped.task
    assert len(frames) == task.t[0] + 1, "the first state and every step, the one that ended the episode included"
    assert task.t[0] == 6 or task.alive[0].sum() == 0, "the episode really ended (the task was not reset)"


def test_render_needs_the_native_backend():
    venv = envs.make_vec_env("predator-prey", 1, n_agents=2, n_opponents=1, backend="supersuit")
    with pytest.raises(RuntimeError, match="native-backend"):
        render_episode(venv, greedy_policy("predator-prey"))


def test_side_by_side_holds_the_last_frame_of_short_episodes():
    short = [np.full((4, 3, 3), v, dtype=np.uint8) for v in (1, 2)]
    long = [np.full((4, 3, 3), v, dtype=np.uint8) for v in (10, 11, 12)]
    frames = side_by_side([short, long])
    assert len(frames) == 3 and all(f.shape == (4, 6, 3) for f in frames)
    assert [int(f[0, 0, 0]) for f in frames] == [1, 2, 2] and [int(f[0, 3, 0]) for f in frames] == [10, 11, 12]
    with pytest.raises(ValueError):
        side_by_side([short, []])


def test_gif_of_two_teams_on_the_same_episode(tmp_path):
    scenario = Scenario(3, 2)
    gif = record_episode_gif(lambda: make_env("predator-prey", scenario, 1, 11, 10),
                             [("Greedy (scripted)", greedy_policy("predator-prey")), ("Random", random_policy(3, 0))],
                             tmp_path / "two.gif", note="seed 11")
    frames = iio.imread(gif)
    height = EpisodeRenderer(note="seed 11").height
    assert frames.shape[1:] == (height, 2 * 512, 3) and 2 <= len(frames) <= 11
    left, right = frames[0, :, :512], frames[0, :, 512:]
    arena = slice(EpisodeRenderer(note="x").caption_height, None)
    assert (left[arena] == right[arena]).all(), "both teams start from the same seeded state"


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    import train

    root = tmp_path_factory.mktemp("render_runs")
    for method in ("cpf-rgr", "transfer"):
        assert train.main(["--method", method, "--agents", "3", "--opponents", "2", *TINY,
                           "--run-dir", str(root / method)]) == 0
    return root


def test_evaluate_renders_every_policy_and_greedy_side_by_side(tiny_runs, tmp_path, capsys):
    import evaluate

    runs = [str(tiny_runs / "cpf-rgr"), str(tiny_runs / "transfer")]
    gif = tmp_path / "sbs.gif"
    assert evaluate.main([*runs, "--episodes", "0", "--render", str(gif)]) == 0
    assert "GIF of CPF-RGR | TRANSFER | Greedy (scripted) on 3v2 (seed 10000)" in capsys.readouterr().out
    frames = iio.imread(gif)
    assert frames.shape[2] == 3 * 512 and 2 <= len(frames) <= 9
    alone = tmp_path / "alone.gif"
    assert evaluate.main([*runs, "--episodes", "0", "--render", str(alone), "--no-references"]) == 0
    assert iio.imread(alone).shape[2] == 2 * 512
