"""The reproduction study (``sweep.py --study paper``): the trials behind the paper's Tables I and III and the
ablations it never ran, and the evaluations each trial runs after training.

Per task, every method (CPF-RGR, TRANSFER, MLP) and seed trains the task's two-stage curriculum (predator-prey
5v2 -> 7v3, defender-attacker 2v3 -> 3v5: the larger scenario starts from the smaller one's weights, as in the
paper); the stage-1 model is tested on its own scenario and on the generalisation sweep around it (Table III), the
final model on the larger scenario (train.py's own evaluation). The ablations of CPF-RGR train on the first
scenario alone with the budget of one stage, so they compare with the stage-1 models of the full methods at the
same budget. ``smoke`` is the same study on one small scenario, for the test suite.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..config import Scenario, parse_scenarios
from ..evaluation import generalization_scenarios
from .config import Point, SweepArgs, make_point

STUDY_CURRICULA = {
    "paper": {"predator-prey": "5v2,7v3", "defender-attacker": "2v3,3v5"},
    "smoke": {"predator-prey": "3v1"},
}
STUDY_METHODS = ("cpf-rgr", "transfer", "mlp")
# CPF-RGR with one piece changed; "no opponent graph" is TRANSFER itself.
ABLATIONS = (
    ("no intrinsic reward", ("--beta", "0")),
    ("intrinsic sign +1", ("--intrinsic-sign", "1")),
    ("no prediction loss", ("--pred-coef", "0", "--beta", "0")),
    ("no LSTM", ("--opponent-summary", "mean")),
)


def generalization_of(scenario: Scenario) -> str:
    """The Table III scenarios around a training scenario, without the scenario itself."""
    return ",".join(str(s) for s in generalization_scenarios(scenario) if s != scenario)


def study_points(args: SweepArgs, train_argv: Sequence[str], root: Path) -> list[Point]:
    """Every trial of the study ``args.study``, validated by train.py's parser."""
    points = []
    for task, curriculum in STUDY_CURRICULA[args.study].items():
        stages = parse_scenarios(curriculum)
        first = stages[0]
        evaluations: tuple[tuple[str, int, str], ...] = (("generalize", 1, generalization_of(first)),)
        if len(stages) > 1:
            evaluations = (("stage1", 1, str(first)), *evaluations)
        label = "-".join(str(s) for s in stages)
        size = ["--curriculum", curriculum, "--total-timesteps", str(args.study_steps * len(stages))]
        for method in STUDY_METHODS:
            for seed in args.seeds:
                points.append(make_point(args, train_argv, root, task, method, seed, label, size,
                                         evaluations=evaluations))
        single = ["--agents", str(first.n_agents), "--opponents", str(first.n_opponents), "--total-timesteps",
                  str(args.study_steps)]
        for variant, variant_argv in ABLATIONS:
            for seed in args.seeds:
                points.append(make_point(args, train_argv, root, task, "cpf-rgr", seed, str(first), single,
                                         variant=variant, variant_argv=variant_argv))
    return points
