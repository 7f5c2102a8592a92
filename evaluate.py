"""Evaluate trained policies beside the random and greedy reference teams: MR, SR and EL with 95% CIs.

    python evaluate.py runs/RUN --episodes 1000                  # Table I block of the run's final scenario
    python evaluate.py runs/RUN --agents 7 --opponents 3         # the same weights on another team size
    python evaluate.py runs/CPF runs/TRANSFER --generalize       # Table III / Fig. 4 sweep, side by side
    python evaluate.py runs/RUN --render episode.gif --plot      # a GIF and the training curves
    python evaluate.py --task predator-prey --agents 5 --opponents 2   # reference teams only
    python evaluate.py models/predator-prey_cpf-rgr_5v2.zip runs/PREY --cross-play   # every predator v every prey
"""

from __future__ import annotations

import sys

from rgr_cli.errors import CLIError, exit_on_error


def main(argv: list[str] | None = None) -> int:
    from rgr_cli.parsing import parse_eval

    args = parse_eval(sys.argv[1:] if argv is None else argv)

    import torch as th

    if args.torch_threads:
        th.set_num_threads(args.torch_threads)

    import dataclasses
    from pathlib import Path

    from rgr_cli import runs
    from rgr_cli.config import DEFAULT_SIZES, METHOD_LABELS, Scenario, parse_scenarios, train_defaults
    from rgr_cli.evaluation import OPPONENT_REFERENCES, REFERENCES, evaluate, generalization_scenarios
    from rgr_cli.media import record_episode_gif
    from rgr_cli.model import load_for_eval, make_env, resolve_device
    from rgr_cli.parsing import check_opponent_policy
    from rgr_cli.plots import plot_capture_curves, plot_generalization, plot_training_curves
    from rgr_cli.rollout import greedy_policy, model_policy, scripted_rule
    from rgr_cli.tables import generalization_table, results_table, write_results

    policies = [runs.resolve_policy(target, args.method, args.task) for target in args.runs]
    tasks = {p.task for p in policies} | ({args.task} if args.task != "auto" else set())
    if len(tasks) > 1:
        raise CLIError(f"the runs were trained on different tasks {sorted(tasks)}; evaluate them separately")
    task = tasks.pop()
    labels = [p.label for p in policies]
    for i, p in enumerate(policies):
        if labels.count(p.label) > 1:
            policies[i] = dataclasses.replace(p, label=f"{p.label} ({Path(args.runs[i]).name})")
    learners = {None if p.plays_team else p.side for p in policies}
    if len(learners) > 1 and not args.cross_play:
        raise CLIError("the policies play different sides; compare them with --cross-play")
    learner = next(iter(learners)) if learners and not args.cross_play else None
    opponents = None
    if args.opponent_policy is not None:
        from rgr_cli.model import side_kwargs

        if args.cross_play:
            raise CLIError("--cross-play takes every policy of both sides as RUN_DIR_OR_MODEL; drop --opponent-policy")
        side_args = dataclasses.replace(train_defaults(task), task=task, learn=learner,
                                        opponent_policy=args.opponent_policy)
        check_opponent_policy(side_args)
        opponents = side_kwargs(side_args, args.seed)["opponent_policy"]
    trained = policies[0].trained_on if policies else Scenario(*DEFAULT_SIZES[task])
    base = Scenario(args.agents or trained.n_agents, args.opponents or trained.n_opponents)
    scenarios = parse_scenarios(args.scenarios) or (generalization_scenarios(base) if args.generalize else [base])
    max_cycles = args.max_cycles or (policies[0].max_cycles if policies else 50)
    # The games' arena and sensing: the options', else the first policy's; each policy adds its own observation's.
    recorded = policies[0].env_options if policies else {}
    arena = {name: value for name in ("density", "sensing_range")
             if (value := getattr(args, name) if getattr(args, name) is not None else recorded.get(name)) is not None}
    device = resolve_device(args.device)
    out_dir = Path(args.out_dir) if args.out_dir else (
        (policies[0].run_dir / runs.EVAL) if policies and policies[0].run_dir else runs.RUNS_ROOT / runs.EVAL
    )

    if args.cross_play and args.episodes:
        from rgr_cli.crossplay import cross_play, cross_play_tables, players, write_cross_play

        blocks, cells = [], []
        named = [f"{p.method} {Path(target).name}" for p, target in zip(policies, args.runs, strict=True)]
        for scenario in scenarios:
            print(f"{task} {scenario}: cross-play, {args.episodes} episodes per pair", flush=True)
            block = cross_play(
                task, scenario, players(policies, named, True), players(policies, named, False), args.episodes,
                args.n_envs, args.seed, max_cycles, deterministic=args.deterministic, device=device, env_options=arena,
                on_result=lambda c: print(f"  {c.team} v {c.opponent}: SR {c.summary.sr:.1f}%  caught "
                                          f"{c.summary.catch_rate:.1f}%", flush=True),
            )
            blocks.append(cross_play_tables(block, f"{task} {scenario}, {args.episodes} test episodes per pair"))
            cells += block
        table = "\n\n".join(blocks)
        paths = write_cross_play(cells, out_dir, table)
        print(table)
        print(f"written: {', '.join(str(p) for p in paths.values())}")
    elif args.episodes:
        references = (REFERENCES if learner is None else OPPONENT_REFERENCES) if args.references else ()
        print(f"{task}: {len(policies)} polic{'y' if len(policies) == 1 else 'ies'} + {len(references)} reference "
              f"teams on {', '.join(map(str, scenarios))}, {args.episodes} episodes each", flush=True)
        summaries = evaluate(
            task, scenarios, policies, references, args.episodes, args.n_envs, args.seed, max_cycles,
            deterministic=args.deterministic, device=device, learner=learner, opponent_policy=opponents,
            env_options=arena,
            on_result=lambda s: print(f"  {s.scenario} {s.policy}: SR {s.sr:.1f}%  caught {s.catch_rate:.1f}%  EL "
                                      f"{s.el:.1f}  MR {s.mr:.2f}", flush=True),
        )
        side = "" if learner is None else f", {learner} (SR: games the {learner} win)"
        if args.opponent_policy is not None:
            side += f", against {args.opponent_policy}"
        title = f"{task}{side}, {args.episodes} test episodes per row (95% CI)"
        if args.generalize:
            table = generalization_table(summaries, title=f"Generalisation: {title}")
            figure = plot_generalization(summaries, out_dir / "generalization.png")
            print(f"figure: {figure}")
        else:
            table = results_table(summaries, title=title)
        paths = write_results(summaries, out_dir, table, stem="generalization" if args.generalize else "results")
        print(table)
        print(f"written: {paths['markdown']}, {paths['csv']}, {paths['json']}")
        if any(s.capture_curve for s in summaries):
            print(f"time to capture: {plot_capture_curves(summaries, out_dir / 'time_to_capture.png')}")

    if args.render:
        def env_for_gif(policy=None):
            own = policy.env_options if policy is not None else {}
            return make_env(task, scenarios[0], 1, args.seed, max_cycles, learner=learner, opponent_policy=opponents,
                            **{**own, **arena})

        teams = [(p.label if learner is None else f"{p.label} {learner}",
                  model_policy(load_for_eval(p.model_path, env_for_gif(p), device), args.deterministic))
                 for p in policies]
        if args.references or not teams:
            teams.append((METHOD_LABELS["greedy"], greedy_policy(task)) if learner is None
                         else (METHOD_LABELS["scripted"], scripted_rule()))
        against = "" if args.opponent_policy is None else f" · against {Path(args.opponent_policy).name}"
        first = policies[0] if policies else None
        gif = record_episode_gif(lambda: env_for_gif(first), teams, args.render, note=f"seed {args.seed}{against}")
        print(f"GIF of {' | '.join(label for label, _ in teams)} on {scenarios[0]} (seed {args.seed}): {gif}")

    if args.export_onnx:
        if not policies:
            raise CLIError("--export-onnx needs a run folder or model file")
        from rgr_cli.model import export_onnx

        print(f"ONNX graph of {policies[0].model_path}: {export_onnx(policies[0], args.export_onnx)}")

    if args.plot:
        run_dirs = [p.run_dir for p in policies if p.run_dir is not None]
        if not run_dirs:
            raise CLIError("--plot needs run folders (with progress.csv or tb/), not bare model files")
        labels = [f"{p.label} {p.trained_on} (seed {runs.load_config(p.run_dir)[0].seed})"
                  for p in policies if p.run_dir is not None]
        try:
            figure = plot_training_curves(run_dirs, labels, out_dir / "training_curves.png")
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        print(f"training curves: {figure}")
    return 0


if __name__ == "__main__":
    exit_on_error(main)
