"""Stop training on the first non-finite number, naming where it appeared."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch as th


class NonFiniteError(RuntimeError):
    """Training produced or received a NaN / infinity; the message says which quantity and when."""


def non_finite_tensors(obj, prefix: str = "") -> list[str]:
    """Dotted names of every tensor / array inside nested dicts and lists that holds a NaN or infinity."""
    bad: list[str] = []
    if isinstance(obj, th.Tensor):
        if obj.is_floating_point() and not bool(th.isfinite(obj).all()):
            bad.append(prefix or "<tensor>")
    elif isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f" and not np.isfinite(obj).all():
            bad.append(prefix or "<array>")
    elif isinstance(obj, Mapping):
        for key, value in obj.items():
            bad += non_finite_tensors(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            bad += non_finite_tensors(value, f"{prefix}[{i}]")
    return bad


def check_step(obs, rewards: np.ndarray, where: str) -> None:
    """Raise :class:`NonFiniteError` if an observation (any key) or a reward of a VecEnv step is not finite."""
    bad = non_finite_tensors(obs if isinstance(obs, Mapping) else {"obs": obs}, "observation")
    if not np.isfinite(rewards).all():
        bad.append("reward")
    if bad:
        rows = np.flatnonzero(~np.isfinite(rewards)).tolist() if "reward" in bad else []
        detail = f" (rows {rows[:5]})" if rows else ""
        raise NonFiniteError(f"non-finite {', '.join(bad)}{detail} from the environment {where}")


def check_losses(values: Mapping[str, float], where: str) -> None:
    """Raise :class:`NonFiniteError` naming every logged ``train/*`` loss that is not finite."""
    bad = [k for k, v in values.items() if k.startswith("train/") and isinstance(v, (int, float, np.floating))
           and not np.isfinite(v)]
    if bad:
        raise NonFiniteError(f"non-finite {', '.join(sorted(bad))} {where}")


def check_model(model, where: str) -> None:
    """Raise :class:`NonFiniteError` naming the parameters / optimizer statistics that are not finite."""
    bad = non_finite_tensors(model.get_parameters())
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise NonFiniteError(f"non-finite model values {', '.join(bad[:5])}{more} {where}")
