"""``RGRPolicy``: an SB3 actor-critic policy on top of :class:`~sb3_rgr.extractor.RGRExtractor`."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_rgr import layout
from sb3_rgr.distributions import FastCategoricalDistribution
from sb3_rgr.extractor import RGRExtractor

EXTRACTOR_KEYS = ("hidden_dim", "lstm_dim", "n_heads", "n_hops", "comm_range", "opponent_graph")


class RGRPolicy(ActorCriticPolicy):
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
    :param features_extractor_class: the extractor (an :class:`RGRExtractor` subclass)
    :param features_extractor_kwargs: further extractor arguments (not the five above)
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
        features_extractor_class: type[RGRExtractor] = RGRExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ):
        layout.check_space(observation_space)
        if optimizer_class is th.optim.Adam and optimizer_kwargs is None:
            # SB3's Adam default plus the fused kernel: the for-loop Adam costs 5x more per step on CPU.
            optimizer_kwargs = {"eps": 1e-5, "fused": True}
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

    def _build(self, lr_schedule: Schedule) -> None:
        if type(self.action_dist) is CategoricalDistribution:
            # Same action net and values, without torch's slow short-axis softmax (see distributions.py).
            self.action_dist = FastCategoricalDistribution(self.action_dist.action_dim)
        super()._build(lr_schedule)
        if self.ortho_init:
            self.pi_features_extractor.reset_parameters()
            if not self.share_features_extractor:
                self.vf_features_extractor.reset_parameters()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        extra = {k: v for k, v in self.features_extractor_kwargs.items() if k not in EXTRACTOR_KEYS}
        data.update(self.extractor_sizes, features_extractor_kwargs=extra)
        return data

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
        """Predicted next opponent positions ``(R, M, 2)`` in each agent's frame (``None`` for TRANSFER)."""
        return self.pi_features_extractor.forward_with_predictions(self._preprocess(obs))[1]


MultiInputRGRPolicy = RGRPolicy
