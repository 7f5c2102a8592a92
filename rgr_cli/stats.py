"""Evaluation statistics: MR, SR and EL of a set of test episodes with 95% confidence intervals.

MR and EL use Student-t intervals of the mean; SR uses the Wilson score interval, which stays inside
[0, 1] and is sensible at SR = 0 % or 100 % where the normal interval collapses to a point. The catch rate (a
mean of per-episode fractions, bounded and piled up near 100 % on big teams) uses a percentile bootstrap over the
episodes, which stays inside the values' range where a t interval would cross 100 %.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from statistics import NormalDist

import numpy as np

CONFIDENCE = 0.95


def t_quantile(df: int, p: float = 0.5 + CONFIDENCE / 2) -> float:
    """Quantile ``p`` of Student's t with ``df`` degrees of freedom.

    Exact for ``df`` 1 and 2; a four-term Cornish-Fisher expansion around the normal quantile otherwise
    (error 4e-3 at df = 3, below 1e-3 from df = 4 on: far below the sampling error it describes).
    """
    if df < 1:
        raise ValueError(f"df must be >= 1, got {df}")
    if df == 1:
        return math.tan(math.pi * (p - 0.5))
    if df == 2:
        return (2 * p - 1) / math.sqrt(2 * p * (1 - p))
    z = NormalDist().inv_cdf(p)
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
    return z + g1 / df + g2 / df**2 + g3 / df**3 + g4 / df**4


def mean_ci(values) -> tuple[float, float]:
    """Mean and the half-width of its 95% t interval (``nan`` half-width for fewer than two values)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan
    sem = float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, t_quantile(x.size - 1) * sem


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


def bootstrap_ci(values, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """The 95% percentile-bootstrap interval ``(low, high)`` of the mean of ``values``: the episodes are resampled
    with replacement ``resamples`` times from a fixed seed, so one set of episodes always gets the same interval
    (``nan`` for fewer than two values).

    :param values: one value per episode
    :param resamples: bootstrap resamples
    :param seed: seed of the resampling
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size), dtype=np.int32)].mean(axis=1)
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(low), float(high)


def wilson(successes: int, n: int) -> tuple[float, float, float]:
    """Success fraction and its 95% Wilson score interval ``(p, low, high)``."""
    if n <= 0:
        return math.nan, math.nan, math.nan
    z = NormalDist().inv_cdf(0.5 + CONFIDENCE / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return p, low, high


@dataclass(frozen=True)
class Summary:
    """The metrics of one policy on one scenario. SR figures are percentages."""

    policy: str
    method: str
    task: str
    scenario: str
    episodes: int
    mr: float
    mr_ci: float
    sr: float
    sr_low: float
    sr_high: float
    el: float
    el_ci: float
    trained_on: str = ""
    catch_rate: float = math.nan
    """Percentage of the task's opponents removed (prey caught, attackers eliminated), the mean over episodes."""
    catch_low: float = math.nan
    catch_high: float = math.nan
    """The 95% percentile-bootstrap interval of :attr:`catch_rate` over the episodes (:func:`bootstrap_ci`)."""
    time_to_capture: float = math.nan
    """Mean step at which a removed opponent was removed (1-based), over every removal."""
    timeouts: float = math.nan
    """Percentage of episodes that reached the time limit without the learner's side winning."""
    losses: float = math.nan
    """Percentage of episodes that the other side ended by winning (a breach, or every prey caught)."""
    capture_curve: list[float] = field(default_factory=list)
    """The time-to-capture curve: entry ``t - 1`` is the percentage of the opponents removed by step ``t``, up to the
    longest episode (the JSON records hold it; the CSV leaves it out)."""

    def as_dict(self) -> dict:
        return asdict(self)


def summarize(
    policy: str,
    method: str,
    task: str,
    scenario: str,
    returns,
    lengths,
    successes,
    trained_on: str = "",
    caught=None,
    opponents=None,
    capture_steps=None,
    timeouts=None,
    capture_times=None,
) -> Summary:
    """Summarise per-episode returns, lengths and success flags, and, when given (see
    :class:`~rgr_cli.rollout.Episodes`), the opponents removed, the steps of their removals and the time-outs."""
    returns, lengths = np.asarray(returns, np.float64), np.asarray(lengths, np.float64)
    successes = np.asarray(successes, dtype=bool)
    if not returns.size == lengths.size == successes.size:
        raise ValueError("returns, lengths and successes must describe the same episodes")
    mr, mr_ci = mean_ci(returns)
    el, el_ci = mean_ci(lengths)
    sr, low, high = wilson(int(successes.sum()), successes.size)
    outcomes = {}
    if caught is not None and opponents is not None and capture_steps is not None and timeouts is not None:
        caught, opponents = np.asarray(caught, np.float64), np.asarray(opponents, np.float64)
        timeouts = np.asarray(timeouts, dtype=bool)
        per_episode = 100 * caught / np.maximum(opponents, 1)
        rate_low, rate_high = bootstrap_ci(per_episode)
        removed = caught.sum()
        outcomes = dict(
            catch_rate=float(per_episode.mean()) if per_episode.size else math.nan,
            catch_low=rate_low, catch_high=rate_high,
            time_to_capture=float(np.sum(capture_steps) / removed) if removed else math.nan,
            timeouts=100 * float(np.mean(timeouts & ~successes)) if successes.size else math.nan,
            losses=100 * float(np.mean(~timeouts & ~successes)) if successes.size else math.nan,
        )
        if capture_times is not None and lengths.size:
            removed_by = np.cumsum(np.bincount(np.asarray(capture_times, np.int64), minlength=int(lengths.max()) + 1))
            total = max(float(opponents.sum()), 1.0)
            outcomes["capture_curve"] = [round(100 * float(c) / total, 3) for c in removed_by[1:]]
    return Summary(
        policy=policy, method=method, task=task, scenario=scenario, episodes=int(successes.size),
        mr=mr, mr_ci=mr_ci, sr=100 * sr, sr_low=100 * low, sr_high=100 * high, el=el, el_ci=el_ci,
        trained_on=trained_on, **outcomes,
    )
