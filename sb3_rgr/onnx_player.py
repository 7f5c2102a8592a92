"""Play a policy exported by :mod:`sb3_rgr.export` with numpy and onnxruntime alone: neither torch nor SB3 is
imported, here or by the tasks it plays (``envs.tasks``), so a robot or a browser-side runtime needs only the
``.onnx`` file. ::

    python -m sb3_rgr.onnx_player policy.onnx --task predator-prey --scenario 20v6 --episodes 100
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sb3_rgr import layout


class OnnxPolicy:
    """An exported policy as a callable from a batch of layout observations (whole teams, ``N`` consecutive rows
    each) to one deterministic action per row.

    :param path: the ``.onnx`` file
    :param threads: onnxruntime's intra-op threads (1: the cost per call is what one core gives)
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.runtime = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.keys = [i.name for i in self.runtime.get_inputs()]
        self.metadata: dict[str, str] = dict(self.runtime.get_modelmeta().custom_metadata_map)
        """What the exporter stored: ``task``, ``side``, ``method``, ``trained_on``, ``env_options`` (JSON)."""

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if layout.ALLIES_ID in obs:
            raise ValueError("the graph reads the team size from whole tables; these observations hold the nearest "
                             "entities only (observe every entity: no observed_allies / observed_opponents)")
        rows = len(obs[layout.SELF])
        feed = {}
        for key in self.keys:
            if key in obs:
                feed[key] = np.ascontiguousarray(obs[key], dtype=np.float32)
            else:  # a landmark table the observation lacks: every landmark absent
                width = obs[layout.OPPONENTS].shape[-1]
                feed[key] = np.zeros((rows, 0, width) if key == layout.LANDMARKS else (rows, 0), np.float32)
        return self.runtime.run(["actions"], feed)[0]

    @property
    def env_options(self) -> dict:
        """The task options of the games the policy was trained in (the observation's, the arena's density)."""
        return json.loads(self.metadata.get("env_options", "{}"))


def play(policy: OnnxPolicy, task: str, n_agents: int, n_opponents: int, episodes: int = 100, n_envs: int = 50,
         seed: int = 10_000, **options) -> dict[str, float]:
    """Play ``episodes`` episodes of the team side on the batched task (every game stepped at once; game ``e``'s
    ``k``-th episode seeded ``seed + e`` then drawn on) and return the success rate, the catch rate (percent) and
    the policy's mean latency per team step (seconds per call over all games, divided by the games)."""
    from envs.tasks import get_task, make_config

    spec = get_task(task)
    config = make_config(task, n_agents=n_agents, n_opponents=n_opponents, **options)
    n_envs = max(1, min(n_envs, episodes))
    sim = spec.task_cls(config, n_envs)
    for e in range(n_envs):
        sim.seed(e, seed + e)
    sim.reset(np.arange(n_envs))
    targets = np.full(n_envs, episodes // n_envs) + (np.arange(n_envs) < episodes % n_envs)
    counts = np.zeros(n_envs, np.int64)
    wins = caught = 0
    spent, calls = 0.0, 0
    while (counts < targets).any():
        obs = sim.observe()
        start = time.perf_counter()
        actions = policy(obs)
        spent, calls = spent + time.perf_counter() - start, calls + 1
        out = sim.step(actions.reshape(n_envs, n_agents))
        done = np.flatnonzero(out["terminated"] | out["truncated"])
        counted = done[counts[done] < targets[done]]
        wins += int(out["success"][counted].sum())
        caught += int((n_opponents - out["alive"][counted]).sum())
        counts[counted] += 1
        if done.size:
            sim.reset(done)
    return {"sr": 100 * wins / episodes, "catch_rate": 100 * caught / (episodes * n_opponents),
            "latency_s": spent / calls / n_envs}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help="an .onnx file written by evaluate.py --export-onnx or sb3_rgr.export")
    parser.add_argument("--task", default=None, help="the task (default: the file's)")
    parser.add_argument("--scenario", default="5v2", help="team v opponents, e.g. 20v6")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=10_000)
    args = parser.parse_args(argv)
    policy = OnnxPolicy(args.model)
    task = args.task or policy.metadata.get("task")
    if task is None:
        parser.error(f"{args.model} names no task: pass --task")
    if policy.metadata.get("plays_team", "true") != "true":
        parser.error(f"{args.model} plays the {policy.metadata.get('side')}; this player plays the team side")
    n, m = (int(x) for x in args.scenario.lower().split("v"))
    result = play(policy, task, n, m, args.episodes, seed=args.seed, **policy.env_options)
    print(f"{task} {n}v{m}, {args.episodes} episodes: SR {result['sr']:.1f}%  caught {result['catch_rate']:.1f}%  "
          f"{1e6 * result['latency_s']:.0f} us per team step")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
