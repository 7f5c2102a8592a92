"""A rollout buffer that keeps teams together and stores the opponent prediction targets."""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

from sb3_rgr import layout


class TeamDictRolloutBufferSamples(NamedTuple):
    observations: TensorDict
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    pred_targets: th.Tensor
    pred_mask: th.Tensor
    active: th.Tensor | None = None


class TeamDictRolloutBuffer(DictRolloutBuffer):
    """Dict rollout buffer whose minibatches are made of whole (env, step) teams.

    The VecEnv rows are team-contiguous (``N`` rows per env copy), so the team of env copy ``e`` at
    step ``t`` is rows ``e * N ... e * N + N - 1`` of step ``t``. The buffer flattens step-major (no
    copy) and shuffles teams, not rows; every minibatch is a sequence of whole teams, each one ``N``
    consecutive rows, which is what :class:`~sb3_rgr.extractor.RGRExtractor` checks.

    ``batch_size`` keeps SB3's meaning, a number of agent rows, and must be a multiple of ``N``;
    a minibatch holds ``batch_size / N`` teams (the last one fewer if they do not divide evenly).
    It also stores the prediction targets and their mask (see :func:`sb3_rgr.layout.prediction_targets`), and
    which rows were in play: a row out of play (an opponent removed from its game while its game goes on) is left
    out of the losses; while every row of a rollout is in play the minibatches carry ``active=None``.

    :param buffer_size: steps per env row (``n_steps``)
    :param observation_space: a Dict space of the entity layout
    :param action_space: action space
    :param device: PyTorch device
    :param gae_lambda: GAE lambda
    :param gamma: discount factor
    :param n_envs: VecEnv rows (env copies times ``N``)
    """

    pred_targets: np.ndarray
    pred_mask: np.ndarray
    active: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
    ):
        self.n_agents = layout.team_size(observation_space)
        self.opponent_rows = layout.table_rows(observation_space)[1]  # a prediction target per opponents-table row
        if n_envs % self.n_agents != 0:
            raise ValueError(f"{n_envs} VecEnv rows are not whole teams of N={self.n_agents} agents")
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        self.pred_targets = np.zeros((self.buffer_size, self.n_envs, self.opponent_rows, 2), dtype=np.float32)
        self.pred_mask = np.zeros((self.buffer_size, self.n_envs, self.opponent_rows), dtype=np.float32)
        self.active = np.ones((self.buffer_size, self.n_envs), dtype=np.float32)
        self.all_active = True
        super().reset()

    def add(  # type: ignore[override]
        self,
        *args,
        pred_targets: np.ndarray | None = None,
        pred_mask: np.ndarray | None = None,
        active: np.ndarray | None = None,
        **kwargs,
    ) -> None:
        """SB3's ``add`` plus the step's prediction targets ``(n_envs, M, 2)`` and mask ``(n_envs, M)``
        (all masked when not given), and which rows were in play ``(n_envs,)`` (all when not given)."""
        if active is not None and not active.all():
            self.active[self.pos] = active
            self.all_active = False
        if pred_targets is None or pred_mask is None:
            self.pred_targets[self.pos] = 0.0
            self.pred_mask[self.pos] = 0.0
        else:
            self.pred_targets[self.pos] = pred_targets
            self.pred_mask[self.pos] = pred_mask
        super().add(*args, **kwargs)

    def get(  # type: ignore[override]
        self,
        batch_size: int | None = None,
    ) -> Generator[TeamDictRolloutBufferSamples, None, None]:
        assert self.full, ""
        n_rows = self.buffer_size * self.n_envs
        if batch_size is None:
            batch_size = n_rows
        if batch_size % self.n_agents != 0:
            raise ValueError(
                f"batch_size={batch_size} counts agent rows and must be a multiple of the team size N={self.n_agents}"
            )
        if not self.generator_ready:
            # Step-major flattening keeps each team's N rows contiguous and is a view, not a copy.
            for key, obs in self.observations.items():
                self.observations[key] = obs.reshape(n_rows, *obs.shape[2:])
            for name in ["actions", "values", "log_probs", "advantages", "returns", "pred_targets", "pred_mask",
                         "active"]:
                array = self.__dict__[name]
                self.__dict__[name] = array.reshape(n_rows, *array.shape[2:])
            self.generator_ready = True

        # SB3's buffers draw from the global numpy generator, which set_random_seed seeds.
        teams = np.random.permutation(n_rows // self.n_agents)  # noqa: NPY002
        teams_per_batch = batch_size // self.n_agents
        for start in range(0, len(teams), teams_per_batch):
            yield self._get_team_samples(teams[start : start + teams_per_batch])

    def _get_team_samples(self, teams: np.ndarray) -> TeamDictRolloutBufferSamples:
        """The rows of whole teams, in team order: each array is gathered as ``(teams, N * F)`` blocks and
        handed to torch without the second copy of SB3's ``to_torch`` (together ~3x cheaper than a
        per-row gather plus a copy)."""

        def take(array: np.ndarray, dtype: type | None = None) -> th.Tensor:
            blocks = array.reshape(array.shape[0] // self.n_agents, -1)[teams]
            rows = blocks.reshape(len(teams) * self.n_agents, *array.shape[1:])
            return th.from_numpy(rows if dtype is None else rows.astype(dtype, copy=False)).to(self.device)

        return TeamDictRolloutBufferSamples(
            observations={key: take(obs) for key, obs in self.observations.items()},
            actions=take(self.actions, np.float32),
            old_values=take(self.values).flatten(),
            old_log_prob=take(self.log_probs).flatten(),
            advantages=take(self.advantages).flatten(),
            returns=take(self.returns).flatten(),
            pred_targets=take(self.pred_targets),
            pred_mask=take(self.pred_mask),
            active=None if self.all_active else take(self.active).flatten(),
        )

    def _get_samples(  # type: ignore[override]
        self,
        batch_inds: np.ndarray,
        env: VecNormalize | None = None,
    ) -> TeamDictRolloutBufferSamples:
        samples = super()._get_samples(batch_inds, env)
        return TeamDictRolloutBufferSamples(
            *samples,
            pred_targets=self.to_torch(self.pred_targets[batch_inds]),
            pred_mask=self.to_torch(self.pred_mask[batch_inds]),
            active=None if self.all_active else self.to_torch(self.active[batch_inds]).flatten(),
        )
