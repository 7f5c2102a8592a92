"""Every shipped policy in ``models/`` loads from its file alone and wins on its scenario; one renders."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch as th

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rgr_cli import runs  # noqa: E402
from rgr_cli.config import Scenario  # noqa: E402
from rgr_cli.evaluation import evaluate  # noqa: E402
from sb3_rgr import recipes  # noqa: E402

th.set_num_threads(1)
MODELS = sorted((ROOT / "models").glob("*.zip"))
EPISODES = 50


def test_models_are_shipped_small_and_named_by_scenario():
    assert MODELS, "models/ holds no policy"
    assert sum(p.stat().st_size for p in MODELS) < 20e6
    readme = (ROOT / "models" / "README.md").read_text()
    for path in MODELS:
        task, method, scenario, *rest = path.stem.split("_")
        Scenario.parse(scenario)
        ref = runs.resolve_policy(str(path))
        assert (ref.task, ref.method, str(ref.trained_on)) == (task, method, scenario)
        side = rest[0] if rest and rest[0] in recipes.SIDES[task] else recipes.SIDES[task][0]
        assert (ref.side or recipes.SIDES[task][0]) == side, path.name
        assert path.name in readme, f"{path.name} has no row (and no command) in models/README.md"


@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_every_model_loads_and_wins_on_its_scenario(path):
    """50 test episodes of its own scenario: far above a random team (0 %; a file that loads wrong plays like one),
    and CPF-RGR and MLP files above the greedy team. TRANSFER files are the baseline as trained, not a winner: its
    predator-prey preset final plays 15v5 below greedy (61.7 against 72.7 % over 1000 episodes, models/README.md;
    60 % on these 50), so they are held to the floor only. The weakest file held to greedy, the MLP on predator-prey
    5v2 (92.0 %), leads it by 23 points. A file of the opponents' side plays against the greedy team, above that
    side's random moves."""
    ref = runs.resolve_policy(str(path))
    if not ref.plays_team:
        # The opponents' side against the greedy team, above that side's random moves in its own return (learned
        # attackers may win no game: they can keep out of reach until the time limit, a draw).
        trained, rand = evaluate(ref.task, [ref.trained_on], [ref], ["random"], EPISODES, 25, seed=10_000,
                                 max_cycles=ref.max_cycles, learner=ref.side, env_options=ref.env_options)
        assert trained.mr > rand.mr and trained.sr >= rand.sr, (trained.mr, rand.mr, trained.sr, rand.sr)
        return
    # Both teams play the file's games: a swarm file's arena grows with the teams and its agents sense within a range.
    trained, greedy = evaluate(ref.task, [ref.trained_on], [ref], ["greedy"], EPISODES, 25, seed=10_000,
                               max_cycles=ref.max_cycles, env_options=ref.env_options)
    assert trained.episodes == greedy.episodes == EPISODES
    assert trained.sr >= 50.0, trained.sr
    if ref.method != "transfer":
        assert trained.sr > greedy.sr, (trained.sr, greedy.sr)


@pytest.mark.slow
def test_a_model_renders_from_a_fresh_clone(tmp_path):
    path = min(MODELS, key=lambda p: p.stat().st_size)
    gif = tmp_path / "out.gif"
    result = subprocess.run([sys.executable, "evaluate.py", str(path), "--render", str(gif), "--episodes", "0"],
                            cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert gif.stat().st_size > 10_000
