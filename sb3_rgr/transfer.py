"""Size-agnostic weights: load a saved model's parameters into a model built for another team size.

SB3's ``load`` refuses an env whose observation space differs from the saved one, yet the CPF-RGR
and TRANSFER weights do not depend on ``N`` or ``M``. :func:`load_into` copies the parameters
unchanged into a model that was built for the new env (with the same policy kwargs);
:meth:`sb3_rgr.rgr_ppo.RGRPPO.load_for_env` builds that model from the file's policy kwargs.
"""

from __future__ import annotations

import io
import pathlib

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file


def saved_policy_kwargs(path: str | pathlib.Path | io.BufferedIOBase) -> dict:
    """The ``policy_kwargs`` recorded in a model zip (device entry dropped)."""
    data, _, _ = load_from_zip_file(path, load_data=True, device="cpu")
    if data is None:
        raise ValueError(f"no model data in {path}")
    kwargs = dict(data.get("policy_kwargs", {}))
    kwargs.pop("device", None)
    return kwargs


def load_into(
    model: BaseAlgorithm,
    source: str | pathlib.Path | io.BufferedIOBase | dict[str, th.Tensor],
    include_optimizer: bool = False,
) -> None:
    """Load parameters, unchanged, into ``model`` whatever team size it was built for.

    From a zip, a value function that reads more nearest-first slots than the saved one (an MLP critic built for
    a bigger curriculum stage) gets the saved weights with zeros for the extra slots
    (:meth:`~sb3_rgr.policies.TeamPolicy.widen_state_dict`): the loaded model computes what the saved one did.

    :param model: the target model (e.g. an ``RGRPPO`` built on the new env)
    :param source: a model zip saved by SB3, or a policy ``state_dict`` (loaded as it is)
    :param include_optimizer: also restore the optimizer state (only from a zip); by default the
        target keeps its fresh optimizer, as a curriculum stage starting from a loaded policy would
    """
    optimizer_state = load_policy_state(model.policy, source, device=model.device)
    if include_optimizer:
        if optimizer_state is None:
            raise ValueError("include_optimizer needs a model zip with an optimizer state")
        model.policy.optimizer.load_state_dict(optimizer_state)


def load_policy_state(
    policy: th.nn.Module,
    source: str | pathlib.Path | io.BufferedIOBase | dict[str, th.Tensor],
    device: th.device | str = "cpu",
) -> dict | None:
    """Load a policy's parameters, unchanged, into ``policy`` whatever team size it was built for (the work of
    :func:`load_into`); returns the zip's optimizer state (``None`` for a ``state_dict`` or a zip without one).

    :param policy: the target policy, built with the saved policy kwargs
    :param source: a model zip saved by SB3, or a policy ``state_dict``
    :param device: where the zip's tensors are loaded
    """
    optimizer_state = None
    if isinstance(source, dict):
        policy_state = source
    else:
        data, params, _ = load_from_zip_file(source, load_data=True, device=device)
        policy_state = params["policy"]
        optimizer_state = params.get("policy.optimizer")
        widen = getattr(policy, "widen_state_dict", None)
        if widen is not None and data is not None:
            policy_state = widen(policy_state, data.get("policy_kwargs", {}))
    try:
        policy.load_state_dict(policy_state, strict=True)
    except RuntimeError as error:
        raise ValueError(
            "the saved parameters do not fit this model: it was built with other policy kwargs (hidden_dim, "
            "n_heads, opponent_graph, net_arch, ...). Build it with RGRPPO.load_for_env(path, env) or with the "
            f"saved policy_kwargs. PyTorch said: {error}"
        ) from error
    return optimizer_state
