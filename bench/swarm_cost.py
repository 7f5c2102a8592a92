"""Cost per agent-step as the teams grow at 5v2's density: the env step, the policy forward (torch) and the exported
ONNX graph on onnxruntime, each at every size against 5v2 measured in the same run.

One process, one torch thread, one onnxruntime thread. Each figure is the median of several timing windows, the sizes
alternating window by window so that load from other processes falls on all of them alike. The env steps every game
with random moves (predator-prey, ``density=1``: the arena grows with the teams); the policy acts on the same
observations (deterministic ``predict``, and the ONNX graph of the same weights).

Two views: every entity (``all``), and the nearest ones only (``nearest``: the env sends each agent the teammates and
opponents the policy's locality keeps, ``observed_allies`` / ``observed_opponents`` of the model's
``nearest_allies`` / ``nearest_opponents``, with their identities); the ONNX graph, which takes whole tables, plays
the full view. A second table gives the observation's size: floats per agent row and the observations of a 64-game,
64-step rollout.

    python bench/swarm_cost.py                  # the shipped 5v2 CPF-RGR policy, 5v2 / 20v8 / 50v20 / 100v40
    python bench/swarm_cost.py --observe nearest
    python bench/swarm_cost.py --quick
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
from bench.machine import describe  # noqa: E402
from bench.report import add_markdown_option, section, write_section  # noqa: E402

SIZES = ((5, 2), (20, 8), (50, 20), (100, 40))
MODEL = ROOT / "models" / "predator-prey_cpf-rgr_5v2.zip"
VIEWS = ("all", "nearest")


def _median_window(fn, seconds: float) -> float:
    """Seconds per call of ``fn`` over one window of at least ``seconds``."""
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds and calls >= 3:
            return elapsed / calls


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default=str(MODEL), help="a predator-prey model file (world frame)")
    parser.add_argument("--n-envs", type=int, default=16, help="games stepped together")
    parser.add_argument("--windows", type=int, default=5, help="timing windows per size and part")
    parser.add_argument("--seconds", type=float, default=0.5, help="length of a window")
    parser.add_argument("--quick", action="store_true", help="two short windows")
    parser.add_argument("--observe", nargs="+", choices=VIEWS, default=list(VIEWS),
                        help="all: every entity; nearest: only the entities the model's locality keeps")
    add_markdown_option(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.windows, args.seconds = 2, 0.1

    import torch as th

    th.set_num_threads(1)
    from sb3_rgr import RGRPPO
    from sb3_rgr.export import export_onnx
    from sb3_rgr.onnx_player import OnnxPolicy
    from sb3_rgr.transfer import saved_policy_kwargs

    kwargs = saved_policy_kwargs(args.model)
    view_options = {"all": {}, "nearest": dict(observed_allies=kwargs.get("nearest_allies"),
                                               observed_opponents=kwargs.get("nearest_opponents"))}
    onnx_policy = OnnxPolicy(export_onnx(RGRPPO.load(args.model, device="cpu"),
                                         Path(tempfile.mkdtemp()) / "policy.onnx"))
    rng = np.random.default_rng(0)
    parts: dict[tuple[str, tuple[int, int]], dict[str, object]] = {}
    for view in args.observe:
        for n, m in SIZES:
            venv = envs.make_vec_env("predator-prey", args.n_envs, n_agents=n, n_opponents=m, seed=0, density=1.0,
                                     monitor=False, **view_options[view])
            model = RGRPPO.load_for_env(args.model, venv, n_steps=1, batch_size=venv.num_envs, device="cpu")
            obs = venv.reset()
            moves = rng.integers(5, size=(8, venv.num_envs))
            parts[(view, (n, m))] = dict(venv=venv, model=model, obs=obs, moves=moves, step=0)

    def env_step(p):
        p["venv"].step(p["moves"][p["step"] % 8])
        p["step"] += 1

    timers = {
        "env step": env_step,
        "policy forward (torch)": lambda p: p["model"].predict(p["obs"], deterministic=True),
        "ONNX graph (onnxruntime)": lambda p: onnx_policy(p["obs"]),
    }
    # The graph takes whole tables: it plays the full view only.
    timed = [(name, key) for name in timers for key in parts if key[0] == "all" or not name.startswith("ONNX")]
    seconds: dict[tuple[str, tuple[str, tuple[int, int]]], list[float]] = {}
    for _ in range(args.windows):
        for name, key in timed:
            fn, p = timers[name], parts[key]
            seconds.setdefault((name, key), []).append(_median_window(lambda f=fn, q=p: f(q), args.seconds))
    rows = []
    for name, (view, (n, m)) in timed:
        base = statistics.median(seconds[(name, (view, SIZES[0]))]) / (args.n_envs * SIZES[0][0])
        per_agent = statistics.median(seconds[(name, (view, (n, m)))]) / (args.n_envs * n)
        rows.append(f"| {name} | {view} | {n}v{m} | {1e6 * per_agent:.2f} | {per_agent / base:.2f} |")
    table = "\n".join(["| part | view | size | us per agent-step | x 5v2 |", "|---|---|---|---|---|", *rows])
    sizes = ["| view | size | floats per agent row | GiB per 64 x 64 rollout |", "|---|---|---|---|"]
    for (view, (n, m)), p in parts.items():
        floats = sum(v[0].size for v in p["obs"].values())
        sizes.append(f"| {view} | {n}v{m} | {floats} | {4 * floats * 64 * 64 * n / 2**30:.3f} |")
    nearest = view_options["nearest"]
    views = (f"all: every agent observes every teammate and opponent; nearest: only its {nearest['observed_allies']} "
             f"nearest teammates and {nearest['observed_opponents']} nearest opponents, the model's locality, with "
             "their identities (`--observe nearest`)")
    body = f"{table}\n\nThe observations (every key, float32):\n\n" + "\n".join(sizes)
    print(f"machine: {describe()}\n{args.n_envs} games, predator-prey at density 1; {views}\n\n{body}")
    write_section(args.markdown, section(
        "Cost per agent-step as the teams grow", __file__, argv if argv is not None else sys.argv[1:],
        f"Microseconds per agent-step of the env step (random moves), the policy's forward (deterministic predict, "
        f"`{Path(args.model).name}`) and its ONNX graph, {args.n_envs} games of predator-prey at 5v2's density "
        "(`density=1`), one thread, each beside 5v2 of the same view measured in the same run (median of "
        f"{args.windows} alternating windows). Views: {views}.", body))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
