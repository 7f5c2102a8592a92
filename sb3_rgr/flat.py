"""The MLP baseline's features: the entity rows (landmarks included) flattened into one vector, nearest first."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch.nn import functional as F

from sb3_rgr import layout
from sb3_rgr.modules import nearest_entities, tracing


def nearest_slots(rows: th.Tensor, mask: th.Tensor, slots: int) -> tuple[th.Tensor, th.Tensor]:
    """The ``slots`` present entities nearest to the agent, nearest first, zero-padded.

    :param rows: ``(R, K, F_e)`` entity rows, relative position first
    :param mask: ``(R, K)``
    :param slots: how many rows to keep (more than ``K``: zero rows with mask 0 are appended)
    :return: ``(R, slots, F_e)`` and ``(R, slots)``
    """
    n_entities = rows.shape[1]
    if tracing():  # a traced graph pads whatever the size: the absent rows sort last and come out zero
        rows, mask = F.pad(rows, (0, 0, 0, slots)), F.pad(mask, (0, slots))
    elif n_entities < slots:
        rows = F.pad(rows, (0, 0, 0, slots - n_entities))
        mask = F.pad(mask, (0, slots - n_entities))
    picked, kept, _ = nearest_entities(rows, mask, slots)
    return picked * kept[..., None], kept


class EntityMLPExtractor(BaseFeaturesExtractor):
    """``[self, allies, opponents, landmarks]`` as one flat vector for a plain MLP (the ``--method mlp`` baseline).

    Teammates, opponents and landmarks are sorted nearest-first (present / alive ones first), each row followed
    by its mask, so a slot means "the k-th nearest" rather than an arbitrary index. The number of slots is
    fixed when the model is built (by default the training scenario's ``N - 1``, ``M`` and ``L``): on another
    team size the nearest ones fill the slots, missing ones are zero rows with mask 0, so a trained MLP
    still runs (without any claim that it generalises); an observation without a landmark table fills the
    landmark slots with zero rows. It has no parameters; SB3's ``net_arch`` MLP sits on top.

    :param observation_space: a Dict space of :mod:`sb3_rgr.layout`
    :param ally_slots: teammate slots (``None``: the space's ``N - 1``)
    :param opponent_slots: opponent slots (``None``: the space's ``M``)
    :param landmark_slots: landmark slots (``None``: the space's ``L``, 0 without a landmark table)
    :param self_position: the vector starts with the whole self row; ``False``: without its world position
        ``self[:2]`` (:class:`~sb3_rgr.extractor.RGRExtractor`)
    """

    def __init__(self, observation_space: spaces.Dict, ally_slots: int | None = None,
                 opponent_slots: int | None = None, landmark_slots: int | None = None, self_position: bool = True):
        ally_rows, opponent_rows = layout.table_rows(observation_space)
        self.ally_slots = ally_rows if ally_slots is None else ally_slots
        self.opponent_slots = opponent_rows if opponent_slots is None else opponent_slots
        self.landmark_slots = layout.landmark_count(observation_space) if landmark_slots is None else landmark_slots
        if self.ally_slots < 0 or self.opponent_slots < 1 or self.landmark_slots < 0:
            raise ValueError(f"need ally_slots >= 0, opponent_slots >= 1 and landmark_slots >= 0, got {ally_slots}, "
                             f"{opponent_slots}, {landmark_slots}")
        self.self_position = self_position
        self.self_start = 0 if self_position else 2
        """The first self column the vector holds."""
        self.self_dim = self_dim = observation_space[layout.SELF].shape[0] - self.self_start
        self.entity_dim = observation_space[layout.OPPONENTS].shape[1]
        features = self_dim + (self.ally_slots + self.opponent_slots + self.landmark_slots) * (self.entity_dim + 1)
        super().__init__(observation_space, features_dim=features)
        self.flat_dim = features
        """The width of the flat vector."""

    def reset_parameters(self) -> None:
        """Nothing to initialise (the MLP on top is SB3's)."""

    def slots(self) -> tuple[int, int, int]:
        """The teammate, opponent and landmark slot counts."""
        return self.ally_slots, self.opponent_slots, self.landmark_slots

    def columns_of(self, ally_slots: int, opponent_slots: int, landmark_slots: int,
                   device: th.device | str = "cpu") -> th.Tensor:
        """Where the columns of a flat vector with fewer slots lie in this one: entry ``j`` is the column of this
        extractor's output that holds column ``j`` of an extractor with the given slot counts (same space).

        A layer that read the smaller vector reads this one unchanged when its weight moves to these columns and
        the others are zero (:meth:`~sb3_rgr.policies.TeamPolicy.widen_state_dict`): the extra slots hold the
        next-nearest entities, which the smaller vector left out.

        :param device: where the index tensor lives (the weight's device)
        :raises ValueError: a count above this extractor's
        """
        old, new = (ally_slots, opponent_slots, landmark_slots), self.slots()
        if any(o > n for o, n in zip(old, new)):
            raise ValueError(f"cannot narrow slots {new} to {old}; only wider")
        row = self.entity_dim + 1
        parts, start = [th.arange(self.self_dim, device=device)], self.self_dim
        for kept, total in zip(old, new):
            parts.append(th.arange(start, start + kept * row, device=device))
            start += total * row
        return th.cat(parts)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return self.forward_with_predictions(observations)[0]

    def forward_with_predictions(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, None]:
        """
        :param observations: the layout's keys, ``self`` ``(R, F_s)``, ``allies`` ``(R, N - 1, F_e)``, ...,
            ``landmarks`` ``(R, L, F_e)`` optional
        :return: ``(R, features_dim)`` and no opponent predictions
        """
        self_obs = observations[layout.SELF]
        parts = [self_obs[:, self.self_start:]]
        for key, mask_key, slots in (
            (layout.ALLIES, layout.ALLIES_MASK, self.ally_slots),
            (layout.OPPONENTS, layout.OPPONENTS_MASK, self.opponent_slots),
            (layout.LANDMARKS, layout.LANDMARKS_MASK, self.landmark_slots),
        ):
            if slots == 0:
                continue
            if key not in observations:
                # A model with landmark slots on an env without landmarks: every slot absent.
                parts.append(self_obs.new_zeros(self_obs.shape[0], slots * (self.entity_dim + 1)))
                continue
            rows, mask = nearest_slots(observations[key], observations[mask_key], slots)
            parts.append(th.cat([rows, mask[..., None]], dim=-1).flatten(1))
        return th.cat(parts, dim=-1), None


class EntityMLPCriticExtractor(EntityMLPExtractor):
    """A value function's extractor for :class:`~sb3_rgr.policies.RGRPolicy`: the MLP baseline's flat
    nearest-first vector through one ``Linear + tanh`` layer of ``features_dim`` units, so it plugs into the
    critic branch of SB3's ``mlp_extractor``, which expects the policy extractor's width.

    Only the value function reads it, and only during training (on the training scenario's sizes), so the
    fixed slot counts cost the policy none of its size-agnosticism; it is a fraction of a graph extractor's
    compute per update.

    :param observation_space: a Dict space of :mod:`sb3_rgr.layout`
    :param features_dim: output width (the policy extractor's)
    :param ally_slots: teammate slots (``None``: the space's ``N - 1``)
    :param opponent_slots: opponent slots (``None``: the space's ``M``)
    :param landmark_slots: landmark slots (``None``: the space's ``L``, 0 without a landmark table)
    :param self_position: whether the vector holds the self row's world position (:class:`EntityMLPExtractor`)
    """

    def __init__(self, observation_space: spaces.Dict, features_dim: int, ally_slots: int | None = None,
                 opponent_slots: int | None = None, landmark_slots: int | None = None, self_position: bool = True):
        super().__init__(observation_space, ally_slots=ally_slots, opponent_slots=opponent_slots,
                         landmark_slots=landmark_slots, self_position=self_position)
        self._features_dim = features_dim
        self.linear = th.nn.Linear(self.flat_dim, features_dim)

    def forward_with_predictions(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, None]:
        """
        :param observations: the layout's keys with ``R`` rows
        :return: ``(R, features_dim)`` and no opponent predictions
        """
        return th.tanh(self.linear(super().forward_with_predictions(observations)[0])), None
