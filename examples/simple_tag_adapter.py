"""Train RGRPPO on mpe2's simple_tag through the flat-observation adapter (``simple_tag_v4`` on mpe2 1.2,
``simple_tag_v3`` on mpe2 1.1, whichever is installed: :func:`sb3_rgr.adapters.simple_tag_module`), then test it
beside the scripted chaser and a random team on the same seeded test episodes.

The adversaries are the learning team; the good agents flee by a scripted rule inside the adapter (or move at
random). The obstacles are the layout's landmarks, which the policy reads; ``--no-landmarks`` drops them from the
observation (the same world, the comparable run without landmarks). SuperSuit turns the adapter into an SB3
VecEnv, exactly as for any PettingZoo parallel env that follows (or is adapted to) the entity layout. The model
uses the library's tuned settings (:mod:`sb3_rgr.recipes`: the learning rate held then linear, entropy 0.003, 4
epochs, an MLP critic for CPF-RGR / TRANSFER that reads the agents, and the landmarks for TRANSFER only, ...),
with the slot counts of this team.

A catch is one adversary touching one good agent at one step, which is what simple_tag pays the adversaries for
(+10 to every adversary per touching pair, its unshaped reward); the adversaries' return is one adversary's
(they all get the same). The table gives both per test episode with 95 % t intervals, the episodes with at least
one catch with a Wilson interval, and the training's wall and CPU time (``--eval-every`` adds a learning curve).

    python examples/simple_tag_adapter.py                        # CPF-RGR with landmarks, 81,920 env steps
    python examples/simple_tag_adapter.py --no-landmarks
    python examples/simple_tag_adapter.py --method transfer --seed 1
    python examples/simple_tag_adapter.py --env-steps 90000 --eval-every 10000   # with a learning curve
    python examples/simple_tag_adapter.py --num-adversaries 8 --num-good 3 --distance-prior 2   # nearest-first start

``studies/simple_tag_study.py`` runs every method on 3 seeds and writes the table of
docs/decisions/0030-simple-tag-landmarks-and-critic.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch as th
import tyro
from stable_baselines3.common.callbacks import BaseCallback

from sb3_rgr import recipes
from sb3_rgr.adapters import FlatLayoutAdapter, chase_actions, simple_tag_adapter, supersuit_vec_env
from sb3_rgr.rgr_ppo import RGRPPO

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rgr_cli.stats import mean_ci, wilson  # noqa: E402

CATCH_REWARD = 10.0
"""What simple_tag pays every adversary per touching (adversary, good agent) pair and step (its unshaped
``adversary_reward``): an adversary's reward divided by it is the step's catches."""
METHOD_NAMES = {"cpf-rgr": "CPF-RGR", "transfer": "TRANSFER", "mlp": "MLP"}


@dataclass
class Args:
    seed: int = 0
    """seed of the model and of the training env copies"""
    method: Literal["cpf-rgr", "transfer", "mlp"] = "cpf-rgr"
    """CPF-RGR, the TRANSFER baseline (RGRPolicy without the opponent graph) or the MLP method (EntityMLPPolicy)"""
    num_adversaries: int = 3
    """adversaries: the learning team"""
    num_good: int = 1
    """good agents: the scripted opponents"""
    num_obstacles: int = 2
    """obstacles: the landmarks of the entity layout (static entities, one row each)"""
    landmarks: bool = True
    """observe the obstacles as the landmark table (--no-landmarks drops them: the run without landmarks)"""
    distance_prior: float = 0.0
    """CPF-RGR / TRANSFER: the agent graph's attention starts weighted towards the nearest good agents by a learned
    -kappa * distance score term starting at this kappa (0: none, the recipe's; RGRPolicy's distance_prior)"""
    max_cycles: int = 25
    """episode length (mpe2's default)"""
    prey: str = "flee"
    """good-agent policy inside the adapter: 'flee' or 'random'"""
    env_steps: int = 81_920
    """training budget in environment steps (one step of one game; SB3 counts num_adversaries rows per step); the
    study's (studies/simple_tag_study.py)"""
    n_envs: int = 32
    """copies of simple_tag in training (each gives one VecEnv row per adversary); the study's
    (docs/decisions/0030), one worker's share of train.py's 64 games over its two workers"""
    n_steps: int = recipes.TUNED.n_steps
    """steps per copy in one rollout; the recipe's"""
    test_episodes: int = 400
    """test episodes of the final evaluation (a multiple of test_envs)"""
    test_envs: int = 20
    """copies of simple_tag in the evaluation"""
    test_seed: int = 10_000
    """seed of the test episodes: the same episodes for the trained model, the chaser and the random team"""
    eval_every: int = 0
    """env steps between evaluations during training on curve_episodes test episodes (0: none): a learning
    curve"""
    curve_episodes: int = 100
    """test episodes of each curve point (a multiple of test_envs)"""
    baselines: bool = True
    """also test the scripted chaser and a random team (--no-baselines: only the trained model)"""
    save_dir: str = "runs/simple_tag"
    """where the model zip goes ('' : not saved)"""
    result_json: str = ""
    """write the run's per-episode results, summary and times here ('' : not written)"""
    threads: int = 1
    """torch threads"""


def make_adapter(args: Args) -> FlatLayoutAdapter:
    return simple_tag_adapter(args.num_good, args.num_adversaries, args.num_obstacles, args.max_cycles, args.prey,
                              landmarks=args.landmarks)


def row_name(method: str, landmarks: bool) -> str:
    """The table's name of a learned row."""
    return METHOD_NAMES[method] + ("" if landmarks else ", no landmarks")


def policy_kwargs(args: Args, settings: recipes.Settings) -> dict[str, Any]:
    """The recipe's policy kwargs for this team, with ``--distance-prior`` for the graph methods."""
    kwargs = recipes.policy_kwargs(args.method, args.num_adversaries, args.num_good, settings)
    if args.distance_prior:
        if args.method == "mlp":
            raise ValueError("--distance-prior is an argument of the graph methods (cpf-rgr, transfer), not of mlp")
        kwargs["distance_prior"] = args.distance_prior
    return kwargs


def build_model(args: Args, env) -> RGRPPO:
    """RGRPPO with the library's tuned settings (:data:`sb3_rgr.recipes.TUNED`), its slots sized for this team.

    simple_tag is no task of the recipe table (:func:`sb3_rgr.recipes.get` refuses it), so this uses the pieces
    train.py builds its models with: :func:`~sb3_rgr.recipes.policy_kwargs`, :func:`~sb3_rgr.recipes.ppo_kwargs`
    and the held-then-linear learning rate with one rollout of lead (see :class:`~sb3_rgr.recipes.HeldThenLinear`).
    """
    settings = dataclasses.replace(recipes.TUNED, n_envs=args.n_envs, n_steps=args.n_steps,
                                   max_cycles=args.max_cycles)
    lr = recipes.HeldThenLinear(settings.learning_rate, settings.lr_decay_from,
                                lead=settings.n_envs * settings.n_steps / args.env_steps)
    return RGRPPO(
        recipes.POLICIES[args.method], env, learning_rate=lr, **recipes.ppo_kwargs(settings, args.num_adversaries),
        policy_kwargs=policy_kwargs(args, settings),
        seed=args.seed, device="cpu", verbose=0,
    )


def run_episodes(act: Callable[[dict], np.ndarray], args: Args, episodes: int) -> dict[str, list[float]]:
    """Play ``episodes`` seeded test episodes (``args.test_seed``) and count every episode's catches and return.

    The copies are seeded (copy ``i`` with ``test_seed + i``) and the flee rule draws nothing, so a copy's
    episodes start from the same states whatever the team does: every row of the table meets the same episodes.

    :param act: ``(batched layout observation) -> (rows,)`` actions
    :param episodes: test episodes, a multiple of ``args.test_envs`` (each copy plays ``episodes / test_envs``)
    :return: ``catches`` and ``returns`` per episode, copy by copy
    """
    if episodes % args.test_envs:
        raise ValueError(f"test episodes ({episodes}) must be a multiple of test_envs ({args.test_envs})")
    per_copy = episodes // args.test_envs
    env = supersuit_vec_env(make_adapter(args), n_envs=args.test_envs, seed=args.test_seed, monitor=False)
    obs = env.reset()
    n = args.num_adversaries
    caught = np.zeros(args.test_envs)
    done_episodes: list[list[tuple[float, float]]] = [[] for _ in range(args.test_envs)]
    while min(len(d) for d in done_episodes) < per_copy:
        obs, rewards, dones, _ = env.step(act(obs))
        # Every adversary gets the same reward; row 0 of each copy (adversary_0) carries the copy's.
        caught += np.asarray(rewards[::n], dtype=np.float64) / CATCH_REWARD
        for i in np.flatnonzero(dones[::n]):
            if len(done_episodes[i]) < per_copy:
                done_episodes[i].append((round(caught[i]), caught[i] * CATCH_REWARD))
            caught[i] = 0.0
    env.close()
    pairs = [p for d in done_episodes for p in d]
    return dict(catches=[float(c) for c, _ in pairs], returns=[float(r) for _, r in pairs])


def model_actor(model: RGRPPO) -> Callable[[dict], np.ndarray]:
    return lambda obs: model.predict(obs, deterministic=True)[0]


def random_actor(seed: int) -> Callable[[dict], np.ndarray]:
    rng = np.random.default_rng(seed)
    return lambda obs: rng.integers(5, size=len(obs["self"]))


def summarize(catches, returns) -> dict[str, float]:
    """Means per episode with 95 % t intervals, and the episodes with a catch (%) with a Wilson interval."""
    c, c_ci = mean_ci(catches)
    r, r_ci = mean_ci(returns)
    hit, low, high = wilson(int(np.sum(np.asarray(catches) > 0)), len(catches))
    return dict(episodes=len(catches), catches=c, catches_ci=c_ci, ret=r, ret_ci=r_ci, caught=100 * hit,
                caught_low=100 * low, caught_high=100 * high)


class CurveCallback(BaseCallback):
    """Tests the model every ``every`` env steps (at the end of a rollout) on the first test episodes: a learning
    curve. Its time is kept apart, so the training's wall and CPU time leave it out."""

    def __init__(self, args: Args):
        super().__init__()
        self.args, self.next_at, self.points, self.wall, self.cpu = args, args.eval_every, [], 0.0, 0.0

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        env_steps = self.num_timesteps // self.args.num_adversaries
        if env_steps < self.next_at:
            return
        self.next_at += self.args.eval_every
        wall, cpu = time.perf_counter(), time.process_time()
        s = summarize(**run_episodes(model_actor(self.model), self.args, self.args.curve_episodes))
        self.points.append(dict(env_steps=env_steps, **s))
        self.wall += time.perf_counter() - wall
        self.cpu += time.process_time() - cpu
        print(f"  {env_steps:>8d} env steps: catches/episode {s['catches']:.2f} +- {s['catches_ci']:.2f}, "
              f"caught in {s['caught']:.0f} % of episodes", flush=True)


def train(args: Args) -> tuple[RGRPPO, dict[str, Any]]:
    """Train one model; returns it and its times (wall and CPU, curve evaluations left out) and curve."""
    th.set_num_threads(args.threads)
    env = supersuit_vec_env(make_adapter(args), n_envs=args.n_envs, seed=args.seed)
    model = build_model(args, env)
    curve = CurveCallback(args) if args.eval_every else None
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(args.env_steps * args.num_adversaries, callback=curve)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    env.close()
    if curve is not None:
        wall, cpu = wall - curve.wall, cpu - curve.cpu
    return model, dict(train_wall_s=wall, train_cpu_s=cpu, curve=[] if curve is None else curve.points)


def test_row(name: str, act: Callable[[dict], np.ndarray], args: Args) -> dict[str, Any]:
    """One row of the table: the per-episode results on the test episodes, their summary and the test time."""
    wall, cpu = time.perf_counter(), time.process_time()
    episodes = run_episodes(act, args, args.test_episodes)
    return dict(row=name, **episodes, summary=summarize(**episodes), test_wall_s=time.perf_counter() - wall,
                test_cpu_s=time.process_time() - cpu)


def baseline_rows(args: Args) -> list[dict[str, Any]]:
    """The scripted chaser (every adversary moves straight at the good agent) and a random team."""
    return [test_row("scripted chaser", chase_actions, args), test_row("random", random_actor(args.test_seed), args)]


def fmt(mean: float, half: float, digits: int = 2) -> str:
    half_text = "n/a" if math.isnan(half) else f"{half:.{digits}f}"
    return f"{mean:.{digits}f} ± {half_text}"


TABLE_HEADER = ("| row | seed | catches / episode | adversary return / episode | episodes with a catch (%) "
                "| train wall (min) | train CPU (min) |\n|---|---|---|---|---|---|---|")


def table_line(row: str, seed: str, s: dict[str, float], wall: float | None = None, cpu: float | None = None) -> str:
    """A markdown row: means ± 95 % half-widths, the catch rate with its Wilson interval, times in minutes."""
    caught = f"{s['caught']:.1f} [{s['caught_low']:.1f}, {s['caught_high']:.1f}]"
    if math.isnan(s["caught_low"]):
        caught = f"{s['caught']:.1f} [n/a]"  # one seed: no interval over seeds
    times = [f"{t / 60:.1f}" if t is not None else "-" for t in (wall, cpu)]
    return (f"| {row} | {seed} | {fmt(s['catches'], s['catches_ci'])} | {fmt(s['ret'], s['ret_ci'], 1)} "
            f"| {caught} | {times[0]} | {times[1]} |")


def main(args: Args) -> dict[str, Any]:
    name = row_name(args.method, args.landmarks and args.num_obstacles > 0)
    print(f"training {name}, seed {args.seed}, {args.env_steps} env steps", flush=True)
    model, times = train(args)
    result = dict(args=dataclasses.asdict(args), **test_row(name, model_actor(model), args), **times)
    if args.save_dir:
        os.makedirs(args.save_dir, exist_ok=True)
        tag = f"simple-tag__{args.method}__{'landmarks' if args.landmarks else 'no-landmarks'}__{args.seed}"
        model.save(os.path.join(args.save_dir, f"{tag}.zip"))
    rows = [result] + (baseline_rows(args) if args.baselines else [])
    if args.result_json:
        Path(args.result_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.result_json).write_text(json.dumps(result))
    print(f"\n{args.test_episodes} test episodes (seed {args.test_seed}), 95 % intervals over episodes\n")
    print(TABLE_HEADER)
    for r in rows:
        trained = r is result
        print(table_line(r["row"], str(args.seed) if trained else "-", r["summary"],
                         r["train_wall_s"] if trained else None, r["train_cpu_s"] if trained else None))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
