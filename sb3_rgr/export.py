"""A trained policy as an ONNX graph that plays any team size, for runtimes without PyTorch (:mod:`sb3_rgr.onnx`).

The graph takes the layout's tables (:mod:`sb3_rgr.layout`; no ``team`` key) with the rows, the teammates, the
opponents and the landmarks as dynamic axes, and returns the deterministic action of every row and the action
logits. Rows must come as whole teams, ``N`` consecutive rows per team (a VecEnv step's order), as for ``predict``.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_rgr import layout

INPUTS = (layout.SELF, layout.ALLIES, layout.ALLIES_MASK, layout.OPPONENTS, layout.OPPONENTS_MASK)
"""The graph's inputs, in order; a policy built with landmarks adds :data:`~sb3_rgr.layout.LANDMARK_KEYS`."""
OUTPUTS = ("actions", "logits")
"""The graph's outputs: ``(R,)`` int64 deterministic actions and ``(R, n_actions)`` float32 logits."""
OPSET = 17


class _ActionGraph(nn.Module):
    """The actor of a policy from the layout's tables to its deterministic action: what ``predict`` computes."""

    def __init__(self, policy, keys: tuple[str, ...]) -> None:
        super().__init__()
        self.policy, self.keys = policy, keys

    def forward(self, *tables: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        obs = dict(zip(self.keys, tables))
        features = self.policy.pi_features_extractor(obs)
        logits = self.policy.action_net(self.policy.mlp_extractor.forward_actor(features))
        return logits.argmax(dim=-1), logits


def input_keys(policy) -> tuple[str, ...]:
    """The graph inputs of ``policy``: :data:`INPUTS`, plus the landmark tables where its space has them."""
    space = policy.observation_space
    return INPUTS + (layout.LANDMARK_KEYS if layout.landmark_count(space) else ())


def example_observation(space: spaces.Dict, n_agents: int = 8, n_opponents: int = 6, n_teams: int = 3,
                        seed: int = 0) -> dict[str, np.ndarray]:
    """Random observations of ``n_teams`` teams in ``space``'s column layout at another size, some entities absent:
    the example the graph is traced on, larger than any locality keeps so that every selection is recorded."""
    rng = np.random.default_rng(seed)
    rows = n_teams * n_agents
    entity_dim = space[layout.OPPONENTS].shape[1]
    sizes = {layout.ALLIES: n_agents - 1, layout.OPPONENTS: n_opponents,
             layout.LANDMARKS: space[layout.LANDMARKS].shape[0] if layout.LANDMARKS in space.spaces else 0}
    obs = {layout.SELF: rng.uniform(-2, 2, (rows, space[layout.SELF].shape[0])).astype(np.float32)}
    for key, mask_key in ((layout.ALLIES, layout.ALLIES_MASK), (layout.OPPONENTS, layout.OPPONENTS_MASK),
                          (layout.LANDMARKS, layout.LANDMARKS_MASK)):
        if key not in space.spaces:
            continue
        k = sizes[key]
        mask = (rng.random((rows, k)) < 0.8).astype(np.float32)
        extra = entity_dim - layout.ENTITY_DIM
        extras = rng.uniform(0, 2, (rows, k, extra)) if extra else None
        obs[key] = layout.entity_rows(rng.uniform(-2, 2, (rows, k, 2)), rng.uniform(-1, 1, (rows, k, 2)), mask, extras)
        obs[mask_key] = mask
    return obs


def export_onnx(model, path: str | Path, metadata: dict[str, str] | None = None, opset: int = OPSET) -> Path:
    """Write ``model``'s policy (an ``RGRPPO`` or its policy) as an ONNX graph to ``path``.

    :param model: a trained model or its :class:`~sb3_rgr.policies.TeamPolicy`
    :param path: the ``.onnx`` file to write
    :param metadata: string pairs stored in the file (``onnxruntime``'s ``custom_metadata_map``), e.g. the task
        and the side it plays, for a reader that has neither the model file nor torch
    :param opset: the ONNX opset
    :return: ``path``
    """
    policy = getattr(model, "policy", model).to("cpu").eval()
    keys = input_keys(policy)
    example = example_observation(policy.observation_space)
    tables = tuple(th.as_tensor(example[k], device="cpu") for k in keys)
    axes = {layout.SELF: {0: "rows"}}
    for key, mask_key, name in ((layout.ALLIES, layout.ALLIES_MASK, "allies"),
                                (layout.OPPONENTS, layout.OPPONENTS_MASK, "opponents"),
                                (layout.LANDMARKS, layout.LANDMARKS_MASK, "landmarks")):
        axes[key] = axes[mask_key] = {0: "rows", 1: name}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with th.no_grad(), warnings.catch_warnings():
        # The tracer warns about every Python int it reads off a shape; the dynamic axes make those symbolic.
        warnings.simplefilter("ignore", th.jit.TracerWarning)
        warnings.simplefilter("ignore", UserWarning)  # the exporter's notes on its own shape inference
        th.onnx.export(_ActionGraph(policy, keys), tables, str(path), input_names=list(keys),
                       output_names=list(OUTPUTS), dynamic_axes={**{k: axes[k] for k in keys},
                                                                 "actions": {0: "rows"}, "logits": {0: "rows"}},
                       opset_version=opset, dynamo=False)
    if metadata:
        import onnx

        graph = onnx.load(str(path))
        for key, value in metadata.items():
            graph.metadata_props.add(key=str(key), value=str(value))
        onnx.save(graph, str(path))
    return path
