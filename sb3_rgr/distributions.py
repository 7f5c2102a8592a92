"""A categorical action distribution that avoids PyTorch's slow CPU softmax over a short last axis."""

from __future__ import annotations

import torch as th
from stable_baselines3.common.distributions import CategoricalDistribution


def log_softmax(logits: th.Tensor) -> th.Tensor:
    """``log_softmax`` over the last axis, written out: PyTorch's CPU kernels for a short last axis (the 5
    moves here) are several times slower than these element-wise kernels, forward and backward."""
    shifted = logits - logits.amax(dim=-1, keepdim=True).detach()
    return shifted - shifted.exp().sum(dim=-1, keepdim=True).log()


class FastCategoricalDistribution(CategoricalDistribution):
    """SB3's :class:`CategoricalDistribution` (same action net, same values) computing log-probabilities,
    entropy, mode and samples from one written-out log-softmax instead of ``torch.distributions.Categorical``,
    which is built only if something asks for ``.distribution``.

    :param action_dim: number of discrete actions
    """

    def proba_distribution(self, action_logits: th.Tensor) -> FastCategoricalDistribution:
        self.log_probs = log_softmax(action_logits)  # (B, A)
        self._distribution: th.distributions.Categorical | None = None
        return self

    @property
    def distribution(self) -> th.distributions.Categorical:  # type: ignore[override]
        if self._distribution is None:
            self._distribution = th.distributions.Categorical(logits=self.log_probs)
        return self._distribution

    @distribution.setter
    def distribution(self, value: th.distributions.Categorical) -> None:
        self._distribution = value

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        return self.log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> th.Tensor:
        return -(self.log_probs.exp() * self.log_probs).sum(dim=-1)

    def sample(self) -> th.Tensor:
        return th.multinomial(self.log_probs.exp(), 1).squeeze(-1)

    def mode(self) -> th.Tensor:
        return self.log_probs.argmax(dim=-1)
