"""Actor-critic policies on the entity layout: ``RGRPolicy`` (CPF-RGR / TRANSFER, on
:class:`~sb3_rgr.extractor.RGRExtractor`) and ``EntityMLPPolicy`` (the MLP baseline), both on ``TeamPolicy``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import is_vectorized_observation, obs_as_tensor
from torch import nn

from sb3_rgr import layout
from sb3_rgr.distributions import FastCategoricalDistribution
from sb3_rgr.extractor import RGRExtractor
from sb3_rgr.flat import EntityMLPCriticExtractor, EntityMLPExtractor

CRITIC_FEATURES = ("graph", "mlp")
EXTRACTOR_KEYS = ("hidden_dim", "lstm_dim", "n_heads", "n_hops", "comm_range", "opponent_graph", "opponent_summary",
                  "relation_residual", "nearest_allies", "nearest_opponents", "landmarks", "nearest_landmarks",
                  "self_position", "distance_prior")


def _adam_kwargs(optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict[str, Any] | None) -> dict | None:
    if optimizer_class is th.optim.Adam and optimizer_kwargs is None:
        # SB3's Adam default plus the fused kernel: the for-loop Adam costs 5x more per step on CPU.
        return {"eps": 1e-5, "fused": True}
    return optimizer_kwargs


class TeamPolicy(ActorCriticPolicy):
    """What :class:`~sb3_rgr.rgr_ppo.RGRPPO` needs of a policy on the entity layout, for any features extractor
    with a ``forward_with_predictions(obs) -> (features, predictions or None)`` method: SB3's ``forward`` /
    ``evaluate_actions`` / ``predict`` plus variants that also return the opponent predictions, and a
    categorical head without torch's slow short-axis softmax. Subclasses choose the extractor.

    :param observation_space: a Dict space of :mod:`sb3_rgr.layout`
    :param action_space: the agents' action space
    :param lr_schedule: learning-rate schedule
    :param kwargs: :class:`~stable_baselines3.common.policies.ActorCriticPolicy`'s arguments
    """

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Space, lr_schedule: Schedule,
                 **kwargs: Any):
        layout.check_space(observation_space)
        kwargs["optimizer_kwargs"] = _adam_kwargs(kwargs.get("optimizer_class", th.optim.Adam),
                                                  kwargs.get("optimizer_kwargs"))
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    @property
    def opponent_graph(self) -> bool:
        """Whether the policy predicts the opponents (CPF-RGR)."""
        return False

    def size_kwargs(self) -> dict[str, Any]:
        """Constructor arguments that the policy derived from the training scenario's sizes; the algorithm adds
        them to its ``policy_kwargs`` so that a model saved and rebuilt for another team size keeps them."""
        return {}

    def widen_state_dict(self, state: dict[str, th.Tensor], saved_kwargs: dict[str, Any]) -> dict[str, th.Tensor]:
        """``state``, saved by a policy built with ``saved_kwargs``, made to fit this one where this one has more
        slots (a curriculum stage whose value function sees more entities than the last one's); the extra
        inputs get zero weights, so the widened policy computes what the saved one did. This base class has
        no slots and returns ``state`` as it is.

        :param state: a policy ``state_dict``
        :param saved_kwargs: the ``policy_kwargs`` it was saved with
        """
        return state

    def _build(self, lr_schedule: Schedule) -> None:
        if type(self.action_dist) is CategoricalDistribution:
            # Same action net and values, without torch's slow short-axis softmax (see distributions.py).
            self.action_dist = FastCategoricalDistribution(self.action_dist.action_dim)
        super()._build(lr_schedule)

    def _features_and_predictions(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Actor latent, critic latent and opponent predictions from one pass over the extractor(s)."""
        obs = self._preprocess(obs)
        features, predictions = self.pi_features_extractor.forward_with_predictions(obs)
        if self.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
        else:
            latent_pi = self.mlp_extractor.forward_actor(features)
            latent_vf = self.mlp_extractor.forward_critic(self.vf_features_extractor(obs))
        return latent_pi, latent_vf, predictions

    def obs_to_tensor(self, observation: np.ndarray | dict[str, np.ndarray]) -> tuple[PyTorchObs, bool]:
        """SB3's ``obs_to_tensor`` (what ``predict`` calls) for the layout's Dict observations, which also works
        for a one-agent team.

        SB3 adds the batch axis of every key with ``reshape((-1, *shape))``; numpy cannot infer ``-1`` for the
        ``allies`` table of shape ``(N - 1, F_e) = (0, F_e)``, which has no elements whatever the batch size.
        The number of rows comes from the ``self`` key instead, which always has some. Keys that the policy's
        space lacks (a landmark table, for a model built without landmarks) are left out: the policy never reads them.

        :param observation: one agent's observation or a batch of rows (a VecEnv step)
        :return: the observation as tensors on the policy's device, and whether it was a batch
        """
        if not isinstance(observation, dict):
            return super().obs_to_tensor(observation)
        known = self.observation_space.spaces  # type: ignore[attr-defined]
        arrays = {key: np.array(value) for key, value in observation.items() if key in known}
        vectorized = any([is_vectorized_observation(arrays[key], self.observation_space[key]) for key in arrays])
        n_rows = len(arrays[layout.SELF]) if vectorized else 1
        batch = {key: value.reshape((n_rows, *self.observation_space[key].shape)) for key, value in arrays.items()}
        return obs_as_tensor(batch, self.device), vectorized

    def _preprocess(self, obs: PyTorchObs) -> dict[str, th.Tensor]:
        # Box-only Dict spaces: SB3's preprocessing is a float cast of every key.
        return {key: value.float() for key, value in obs.items()}  # type: ignore[union-attr]

    def forward_with_predictions(
        self, obs: PyTorchObs, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor | None]:
        """``forward`` that also returns the opponent predictions.

        :param obs: whole teams of rows
        :param deterministic: greedy actions
        :return: actions ``(R, ...)``, values ``(R, 1)``, log-probabilities ``(R,)`` and predictions
            ``(R, M, 2)`` (``None`` without the opponent graph)
        """
        latent_pi, latent_vf, predictions = self._features_and_predictions(obs)
        values = self.value_net(latent_vf)
        distribution = self._get_action_dist_from_latent(latent_pi)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        actions = actions.reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        return actions, values, log_prob, predictions

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        return self.forward_with_predictions(obs, deterministic)[:3]

    def evaluate_actions_with_predictions(
        self, obs: PyTorchObs, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None, th.Tensor | None]:
        """``evaluate_actions`` that also returns the opponent predictions.

        :return: values ``(R, 1)``, log-likelihood ``(R,)``, entropy ``(R,)`` and predictions
            ``(R, M, 2)`` or ``None``
        """
        latent_pi, latent_vf, predictions = self._features_and_predictions(obs)
        distribution = self._get_action_dist_from_latent(latent_pi)
        log_prob = distribution.log_prob(actions)
        values = self.value_net(latent_vf)
        entropy = distribution.entropy()
        return values, log_prob, entropy, predictions

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        return self.evaluate_actions_with_predictions(obs, actions)[:3]

    def predict_opponents(self, obs: PyTorchObs) -> th.Tensor | None:
        """Predicted next opponent positions ``(R, M, 2)`` in each agent's frame (``None`` for TRANSFER; NaN for
        the opponents that the extractor's locality leaves out)."""
        return self.pi_features_extractor.forward_with_predictions(self._preprocess(obs))[1]


class RGRPolicy(TeamPolicy):
    """Actor-critic policy for the entity layout with parameter sharing across agents.

    The extractor's per-agent output ``[m_i, h^c_i]`` feeds SB3's usual heads (``net_arch``, then a
    categorical action head and a scalar value head). SB3's ``forward`` / ``evaluate_actions`` /
    ``predict`` keep their signatures; ``forward_with_predictions`` and
    ``evaluate_actions_with_predictions`` also return the opponent position predictions that
    :class:`~sb3_rgr.rgr_ppo.RGRPPO` needs for its loss and intrinsic reward.

    Initialisation: with ``ortho_init=True`` SB3 applies orthogonal init to every Linear of the
    features extractor too; this policy then restores the extractor's own init
    (:meth:`RGRExtractor.reset_parameters`), while the MLP and the action / value heads keep SB3's
    orthogonal init (gains sqrt(2), 0.01 and 1). The re-init happens in place, after SB3 built the
    optimizer over the same parameter objects, and no module is added after ``_build``.

    :param observation_space: a Dict space of :mod:`sb3_rgr.layout`
    :param action_space: the agents' action space (Discrete in the tasks of this project)
    :param lr_schedule: learning-rate schedule
    :param net_arch: hidden layers of the policy / value MLPs on top of the extractor;
        ``None`` gives ``dict(pi=[hidden_dim], vf=[hidden_dim])``
    :param activation_fn: activation of those MLPs
    :param ortho_init: SB3's orthogonal init of the MLP and heads (the extractor keeps its own)
    :param hidden_dim: extractor latent size ``d``
    :param lstm_dim: state size of the opponent LSTM (``None``: ``d // 2``)
    :param n_heads: team attention heads
    :param n_hops: communication hops ``K``
    :param comm_range: communication radius (``None``: unlimited)
    :param opponent_graph: ``True`` for CPF-RGR, ``False`` for the TRANSFER baseline
    :param opponent_summary: ``"lstm"`` (the paper's, over the alive opponents nearest first) or ``"mean"`` (a
        projected mean over them)
    :param relation_residual: the opponent relation graph adds each opponent's own encoding back to its message
    :param nearest_allies: locality: the teammates each agent reasons over and hears, nearest first (``None``: all)
    :param nearest_opponents: locality: the opponents each agent reasons over, nearest first (``None``: all)
    :param landmarks: the extractors' landmark branch (``None``: when the observation space has a landmark table;
        decided here and saved, so a model keeps its parameters on an env with or without landmarks)
    :param nearest_landmarks: locality: the landmarks each agent attends to, nearest first (``None``: all)
    :param self_position: the extractors read the self row's world position (``False``: only the columns after
        it; :class:`~sb3_rgr.extractor.RGRExtractor`)
    :param distance_prior: the agent graph's attention starts weighted towards the nearest opponents by a learned
        ``- kappa * dist`` score term starting at this ``kappa`` (``0``: none; :class:`~sb3_rgr.extractor.RGRExtractor`)
    :param critic_opponent_graph: with ``share_features_extractor=False``, whether the value function's own
        extractor has the opponent graph (``None``: as the policy's); ``False`` gives CPF-RGR a TRANSFER-sized
        critic, a fraction of the cost, since only the policy needs the predictions
    :param critic_features: the value function's extractor: ``"graph"`` (one like the policy's) or ``"mlp"``
        (:class:`~sb3_rgr.flat.EntityMLPCriticExtractor`, needs ``share_features_extractor=False``)
    :param critic_ally_slots: teammate slots of the ``"mlp"`` critic (``None``: the space's ``N - 1``)
    :param critic_opponent_slots: opponent slots of the ``"mlp"`` critic (``None``: the space's ``M``)
    :param critic_landmark_slots: landmark slots of the ``"mlp"`` critic (``None``: the space's ``L`` with
        ``landmarks``, else 0)
    :param features_extractor_class: the extractor (an :class:`RGRExtractor` subclass)
    :param features_extractor_kwargs: further extractor arguments (not the twelve above)
    :param share_features_extractor: one extractor for actor and critic; when ``False`` the
        predictions come from the actor's extractor
    :param optimizer_class: the optimizer
    :param optimizer_kwargs: its arguments (``None`` with Adam: ``eps=1e-5`` as in SB3, and the fused kernel)
    :param kwargs: the rest of :class:`~stable_baselines3.common.policies.ActorCriticPolicy`'s arguments
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        hidden_dim: int = 32,
        lstm_dim: int | None = None,
        n_heads: int = 1,
        n_hops: int = 3,
        comm_range: float | None = None,
        opponent_graph: bool = True,
        opponent_summary: str = "lstm",
        relation_residual: bool = False,
        nearest_allies: int | None = None,
        nearest_opponents: int | None = None,
        landmarks: bool | None = None,
        nearest_landmarks: int | None = None,
        self_position: bool = True,
        distance_prior: float = 0.0,
        critic_opponent_graph: bool | None = None,
        critic_features: str = "graph",
        critic_ally_slots: int | None = None,
        critic_opponent_slots: int | None = None,
        critic_landmark_slots: int | None = None,
        features_extractor_class: type[RGRExtractor] = RGRExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ):
        features_extractor_kwargs = dict(features_extractor_kwargs or {})
        clash = sorted(set(features_extractor_kwargs) & set(EXTRACTOR_KEYS))
        if clash:
            raise ValueError(f"pass {clash} as RGRPolicy arguments (policy_kwargs), not in features_extractor_kwargs")
        self.extractor_sizes = dict(
            hidden_dim=hidden_dim,
            lstm_dim=lstm_dim,
            n_heads=n_heads,
            n_hops=n_hops,
            comm_range=comm_range,
            opponent_graph=opponent_graph,
            opponent_summary=opponent_summary,
            relation_residual=relation_residual,
            nearest_allies=nearest_allies,
            nearest_opponents=nearest_opponents,
            landmarks=layout.landmark_count(observation_space) > 0 if landmarks is None else landmarks,
            nearest_landmarks=nearest_landmarks,
            self_position=self_position,
            distance_prior=distance_prior,
        )
        self.critic_opponent_graph = opponent_graph if critic_opponent_graph is None else critic_opponent_graph
        if self.critic_opponent_graph != opponent_graph and share_features_extractor:
            raise ValueError("critic_opponent_graph differs from opponent_graph: needs share_features_extractor=False")
        if critic_features not in CRITIC_FEATURES:
            raise ValueError(f"unknown critic_features {critic_features!r}; choose one of {CRITIC_FEATURES}")
        if critic_features != "graph" and share_features_extractor:
            raise ValueError(f"critic_features={critic_features!r} needs share_features_extractor=False")
        self.critic_features = critic_features
        self.critic_slots: dict[str, int] = {}
        if critic_features == "mlp":
            # Fixed here and saved, like the MLP baseline's, so a model moved to another team size keeps them.
            ally_rows, opponent_rows = layout.table_rows(observation_space)
            n_landmarks = layout.landmark_count(observation_space) if self.extractor_sizes["landmarks"] else 0
            self.critic_slots = dict(
                critic_ally_slots=ally_rows if critic_ally_slots is None else critic_ally_slots,
                critic_opponent_slots=opponent_rows if critic_opponent_slots is None else critic_opponent_slots,
                critic_landmark_slots=n_landmarks if critic_landmark_slots is None else critic_landmark_slots,
            )
        if net_arch is None:
            net_arch = dict(pi=[hidden_dim], vf=[hidden_dim])
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            ortho_init=ortho_init,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs={**features_extractor_kwargs, **self.extractor_sizes},
            share_features_extractor=share_features_extractor,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            **kwargs,
        )

    @property
    def opponent_graph(self) -> bool:
        """Whether the extractor reasons about opponents and predicts them (CPF-RGR)."""
        return self.extractor_sizes["opponent_graph"]

    def size_kwargs(self) -> dict[str, Any]:
        return dict(self.critic_slots, landmarks=self.extractor_sizes["landmarks"])

    def widen_state_dict(self, state: dict[str, th.Tensor], saved_kwargs: dict[str, Any]) -> dict[str, th.Tensor]:
        key = "vf_features_extractor.linear.weight"
        if self.critic_features != "mlp" or key not in state:
            return state
        saved = [saved_kwargs.get(name, mine) for name, mine in self.critic_slots.items()]
        if saved == list(self.critic_slots.values()):
            return state
        critic = self.vf_features_extractor
        columns = critic.columns_of(*saved, device=state[key].device)
        if state[key].shape != (critic.linear.weight.shape[0], len(columns)):
            return state  # another architecture: load_state_dict names the mismatch
        weight = state[key].new_zeros(critic.linear.weight.shape)
        weight[:, columns] = state[key]
        return {**state, key: weight}

    def _build(self, lr_schedule: Schedule) -> None:
        if self.critic_features == "mlp":
            self.vf_features_extractor = EntityMLPCriticExtractor(
                self.observation_space, self.features_dim, ally_slots=self.critic_slots["critic_ally_slots"],
                opponent_slots=self.critic_slots["critic_opponent_slots"],
                landmark_slots=self.critic_slots["critic_landmark_slots"],
                self_position=self.extractor_sizes["self_position"],
            )
        elif self.critic_opponent_graph != self.opponent_graph:
            # Replaced before SB3's _build, which initialises the modules and builds the optimizer over them.
            kwargs = {**self.features_extractor_kwargs, "opponent_graph": self.critic_opponent_graph}
            self.vf_features_extractor = self.features_extractor_class(self.observation_space, **kwargs)
        super()._build(lr_schedule)
        if self.ortho_init:
            self.pi_features_extractor.reset_parameters()
            if not self.share_features_extractor:
                self.vf_features_extractor.reset_parameters()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        extra = {k: v for k, v in self.features_extractor_kwargs.items() if k not in EXTRACTOR_KEYS}
        data.update(self.extractor_sizes, critic_opponent_graph=self.critic_opponent_graph,
                    critic_features=self.critic_features, features_extractor_kwargs=extra, **self.critic_slots)
        return data



class EntityMLPPolicy(TeamPolicy):
    """The MLP baseline: plain shared-parameter PPO over the flattened entity rows (no graph, no communication).

    :class:`~sb3_rgr.flat.EntityMLPExtractor` flattens ``[self, allies, opponents, landmarks]`` nearest-first and SB3's
    ``net_arch`` MLP (default two layers of 64, tanh, orthogonal init) feeds the action and value heads.

    :param observation_space: a Dict space of :mod:`sb3_rgr.layout`
    :param action_space: the agents' action space
    :param lr_schedule: learning-rate schedule
    :param net_arch: hidden layers (``None``: ``[64, 64]`` for the actor and the critic each, as SB3's MlpPolicy)
    :param ally_slots: teammate slots of the flat vector (``None``: the training scenario's ``N - 1``)
    :param opponent_slots: opponent slots (``None``: the training scenario's ``M``)
    :param landmark_slots: landmark slots, nearest first (``None``: the training scenario's ``L``, 0 without a
        landmark table)
    :param self_position: the flat vector holds the self row's world position (``False``: only the columns after it)
    :param kwargs: the rest of :class:`~stable_baselines3.common.policies.ActorCriticPolicy`'s arguments
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        ally_slots: int | None = None,
        opponent_slots: int | None = None,
        landmark_slots: int | None = None,
        self_position: bool = True,
        **kwargs: Any,
    ):
        ally_rows, opponent_rows = layout.table_rows(observation_space)
        self.self_position = self_position
        # The slot counts are fixed here and saved, so a model loaded for another team size keeps its input width.
        self.slots = dict(
            ally_slots=ally_rows if ally_slots is None else ally_slots,
            opponent_slots=opponent_rows if opponent_slots is None else opponent_slots,
            landmark_slots=layout.landmark_count(observation_space) if landmark_slots is None else landmark_slots,
        )
        kwargs.pop("features_extractor_class", None)
        kwargs.pop("features_extractor_kwargs", None)
        super().__init__(
            observation_space, action_space, lr_schedule, net_arch=[64, 64] if net_arch is None else net_arch,
            features_extractor_class=EntityMLPExtractor,
            features_extractor_kwargs=dict(self.slots, self_position=self_position), **kwargs,
        )

    def size_kwargs(self) -> dict[str, Any]:
        return dict(self.slots)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("features_extractor_class", None)
        data.pop("features_extractor_kwargs", None)
        data.update(self.slots, self_position=self.self_position)
        return data


MultiInputRGRPolicy = RGRPolicy
