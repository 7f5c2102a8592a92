"""The CPF-RGR features extractor (and its TRANSFER ablation) for Stable-Baselines3."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

from sb3_rgr import layout
from sb3_rgr.modules import (
    AgentGraphReasoning,
    LandmarkAttention,
    OpponentGraphReasoning,
    OpponentLSTM,
    OpponentMean,
    StatePredictor,
    TeamCommunication,
    mlp,
    nearest_entities,
    neighbour_matrix,
    self_as_entity,
    tracing,
)

OPPONENT_SUMMARIES = ("lstm", "mean")


def check_team_rows(team: th.Tensor, n_agents: int) -> None:
    """Raise unless the rows are whole teams: ``R`` a multiple of ``N`` and every group of ``N``
    consecutive rows sharing one team key.

    :param team: ``(R, 2)`` the ``team`` observation
    :param n_agents: ``N``
    """
    rows = team.shape[0]
    hint = (
        "The communication step needs every (env, step) team whole and contiguous, so a minibatch that "
        "mixes teams cannot be used. Train with RGRPPO, whose team rollout buffer (TeamDictRolloutBuffer) "
        "samples whole teams; plain SB3 PPO with its stock DictRolloutBuffer shuffles agent rows and mixes "
        "teams. For predict(), pass the observations of whole teams (all N rows of a VecEnv step)."
    )
    if rows % n_agents != 0:
        raise ValueError(f"RGRExtractor got {rows} rows, not a multiple of the team size N={n_agents}. {hint}")
    keys = team.reshape(rows // n_agents, n_agents, team.shape[-1])
    if bool((keys != keys[:, :1]).any()):
        raise ValueError(
            f"RGRExtractor got a minibatch that mixes teams: some group of N={n_agents} consecutive rows does "
            f"not share one team key. {hint}"
        )


def heard_from_identities(ally_ids: th.Tensor, allies_mask: th.Tensor, n_agents: int) -> th.Tensor:
    """The teammates each agent hears, in the layout's ally-column order (column ``c`` of agent ``i`` is agent
    ``c + (c >= i)``), from the identities of the rows it sees.

    :param ally_ids: ``(R, K)`` the teammate index of each row (-1 absent), ``R = B * N`` rows, teams contiguous
    :param allies_mask: ``(R, K)``
    :param n_agents: ``N``
    :return: ``(R, N - 1)``, the mask of each seen teammate in its column
    """
    rows = ally_ids.shape[0]
    ids = ally_ids.long()
    own = (th.arange(rows, device=ids.device) % n_agents)[:, None]
    present = (allies_mask > 0) & (ids >= 0)
    # Absent rows go to a padding column N - 1, cut off below.
    column = th.where(present, ids - (ids > own).long(), n_agents - 1)
    heard = allies_mask.new_zeros(rows, n_agents).scatter(1, column, allies_mask * present)
    return heard[:, : n_agents - 1]


def _zero_absent(rows: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Rows ``(R, K, F)`` with those of absent entities (``mask`` ``(R, K)`` zero) set to zero."""
    if not tracing() and bool((mask > 0).all()):
        return rows
    return th.where(mask[..., None] > 0, rows, 0.0)


class RGRExtractor(BaseFeaturesExtractor):
    """Relational graph reasoning plus K-hop team communication, per agent row.

    The observation must follow :mod:`sb3_rgr.layout`; the weights never depend on the team size ``N``
    or the number of opponents ``M``, which are read from the tensor shapes at every call, so one model
    runs on any scenario. Rows must arrive as whole teams (``N`` consecutive rows per team, which the
    ``team`` key proves); otherwise a ``ValueError`` is raised.

    With ``opponent_graph=True`` (CPF-RGR): agent graph reasoning ``h^a``, opponent relation graph
    ``H_opp``, state prediction, LSTM ``h^r`` and fusion ``m = FC([h^a, h^r])``. With
    ``opponent_graph=False`` (the TRANSFER baseline): ``m = FC(h^a)`` and no prediction. Both end with
    the interaction module ``h^c`` and output ``[m, h^c]`` (``features_dim = 2 * hidden_dim``).

    Landmarks (the layout's optional static entities): an extractor built with them attends over each agent's
    present landmarks (:class:`~sb3_rgr.modules.LandmarkAttention`, ``h^l``) and fuses the result,
    ``m = FC([h^a, h^r, h^l])`` (TRANSFER: ``FC([h^a, h^l])``). The landmarks get their own attention rather than
    joining the opponents as sources of the agent graph: an obstacle is neither a target nor a teammate, so it
    must not take attention weight from the opponents or enter the relation graph, the predictions and ``h^r``;
    and a separate summary is exactly zero when no landmark is present, so an observation without the table (or
    with every landmark masked) gives the model's output with the landmark branch off. :meth:`reset_parameters`
    zeroes the fusion layer's ``h^l`` columns, so a new policy starts blind to its landmarks and learns to read
    them. Built without them
    (the default on a space without the table), the extractor has no landmark parameter and ignores any landmark
    table the observation holds.

    :param observation_space: a Dict space of the entity layout
    :param hidden_dim: ``d``, the size of every latent but the LSTM's
    :param lstm_dim: state size of the opponent LSTM, ``h^r`` (``None``: ``d // 2``; the LSTM is the
        costliest module per unit of width, and one summary of M opponents needs less than d)
    :param n_heads: heads of the team attention (must divide ``hidden_dim``)
    :param n_hops: ``K``, communication hops
    :param comm_range: communication radius in world units (``None``: every teammate is heard)
    :param opponent_graph: ``True`` for CPF-RGR, ``False`` for TRANSFER
    :param opponent_summary: how ``H_opp`` becomes ``h^r``: the paper's ``"lstm"`` over the alive opponents nearest
        first, or ``"mean"`` (a projected mean over them, :class:`~sb3_rgr.modules.OpponentMean`)
    :param relation_residual: the opponent relation graph adds each opponent's own encoding back to its message
        (:class:`~sb3_rgr.modules.OpponentGraphReasoning`)
    :param nearest_allies: locality: each agent reasons over (relation graph) and hears (communication) only its
        this many nearest present teammates (``None``: all of them, the paper's form)
    :param nearest_opponents: locality: each agent attends to, relates, predicts and summarises only its this many
        nearest alive opponents (``None``: all of them, the paper's form); the other slots' predictions are NaN
        (not predicted), which the prediction loss and the intrinsic reward leave out
    :param landmarks: build the landmark branch (``None``: when the observation space has a landmark table)
    :param nearest_landmarks: locality: each agent attends to only its this many nearest present landmarks
        (``None``: all of them)
    :param self_position: the agent encoder reads the self row's world position ``self[:2]``; ``False``: only the
        columns after it (velocity, and the wall distances of an env with ``wall_view``), so that nothing the
        policy reads depends on where the arena's origin is or how big it is (the position still places the
        agents for ``comm_range``)
    :param distance_prior: the agent graph's attention over the opponents starts weighted towards the nearest ones,
        by a learned ``- kappa * dist`` term in its scores with ``kappa`` starting here
        (:class:`~sb3_rgr.modules.AgentGraphReasoning`; ``0``: no term, the paper's form)
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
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
    ):
        n_agents, _ = layout.check_space(observation_space)
        if nearest_allies is not None and nearest_allies < 0:
            raise ValueError(f"nearest_allies must be >= 0 or None, got {nearest_allies}")
        if nearest_opponents is not None and nearest_opponents < 1:
            raise ValueError(f"nearest_opponents must be >= 1 or None, got {nearest_opponents}")
        if nearest_landmarks is not None and nearest_landmarks < 1:
            raise ValueError(f"nearest_landmarks must be >= 1 or None, got {nearest_landmarks}")
        self.nearest_allies = nearest_allies
        self.nearest_opponents = nearest_opponents
        # With identity keys the tables are shorter than the team, whose size only the space declares.
        self.team_size = n_agents if layout.has_identities(observation_space) else None
        self.nearest_landmarks = nearest_landmarks
        if opponent_summary not in OPPONENT_SUMMARIES:
            raise ValueError(f"unknown opponent_summary {opponent_summary!r}; choose one of {OPPONENT_SUMMARIES}")
        self.opponent_summary = opponent_summary
        super().__init__(observation_space, features_dim=2 * hidden_dim)
        self_dim = observation_space[layout.SELF].shape[0]
        entity_dim = observation_space[layout.OPPONENTS].shape[1]
        self.entity_dim = entity_dim
        self.hidden_dim = hidden_dim
        self.comm_range = comm_range
        self.opponent_graph = opponent_graph
        self.landmarks = layout.landmark_count(observation_space) > 0 if landmarks is None else landmarks

        self.self_position = self_position
        if not self_position and self_dim <= 2:
            raise ValueError(f"self_position=False leaves nothing of a self row of {self_dim} columns to read")
        self.agent_graph = AgentGraphReasoning(
            self_dim if self_position else self_dim - 2, entity_dim, hidden_dim, distance_prior=distance_prior
        )
        if opponent_graph:
            self.relation_graph = OpponentGraphReasoning(entity_dim, hidden_dim, residual=relation_residual)
            self.predictor = StatePredictor(hidden_dim)
            self.lstm_dim = max(hidden_dim // 2, 1) if lstm_dim is None else lstm_dim
            summary = OpponentLSTM if opponent_summary == "lstm" else OpponentMean
            self.opponent_lstm = summary(hidden_dim, self.lstm_dim)
        if self.landmarks:
            self.landmark_attention = LandmarkAttention(entity_dim, hidden_dim)
        fusion_in = self.agent_graph.output_dim + (self.lstm_dim if opponent_graph else 0)
        fusion_in += hidden_dim if self.landmarks else 0
        self.fusion = mlp(fusion_in, hidden_dim)
        self.communication = TeamCommunication(hidden_dim, n_heads=n_heads, n_hops=n_hops)

    def reset_parameters(self) -> None:
        """The extractor's own initialisation: PyTorch's defaults for every layer, a zero output
        layer for the state predictor and the agent graph's distance weight at ``distance_prior``.
        :class:`~sb3_rgr.policies.RGRPolicy` calls it after SB3's orthogonal initialisation, which would
        otherwise overwrite every Linear here."""
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.LSTM)):
                module.reset_parameters()
        if self.agent_graph.distance_weight is not None:
            with th.no_grad():
                self.agent_graph.distance_weight.fill_(self.agent_graph.distance_prior)
        if self.opponent_graph:
            self.predictor.reset_parameters()
        if self.landmarks:
            # The fusion layer starts blind to h^l: a new model's actions do not depend on the landmarks, and it
            # takes them in only as far as their gradient pays, where randomly weighted h^l would be noise the
            # policy must first learn to ignore (docs/decisions/0030-simple-tag-landmarks-and-critic.md).
            with th.no_grad():
                self.fusion[0].weight[:, -self.hidden_dim :].zero_()

    def _landmark_summary(self, observations: dict[str, th.Tensor], h_self: th.Tensor) -> th.Tensor:
        """``h^l`` ``(R, d)`` of the landmark table ``(R, L, F_e)``; zero without a table, as with all landmarks absent.

        :param observations: the layout's keys, the landmark ones optional
        :param h_self: ``(R, d)`` the agents' own encodings
        """
        table = observations.get(layout.LANDMARKS)
        if table is None or table.shape[1] == 0:
            return h_self.new_zeros(h_self.shape[0], self.hidden_dim)
        mask = observations[layout.LANDMARKS_MASK]
        table = _zero_absent(table, mask)
        if self.nearest_landmarks is not None and (table.shape[1] > self.nearest_landmarks or tracing()):
            table, mask, _ = nearest_entities(table, mask, self.nearest_landmarks)
        return self.landmark_attention(h_self, table, mask)

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        """
        :param observations: the layout's keys, ``self`` ``(R, F_s)``, ``allies`` ``(R, N - 1, F_e)``, ...,
            optionally ``landmarks`` ``(R, L, F_e)`` and ``landmarks_mask`` ``(R, L)``
        :return: ``[m, h^c]`` of shape ``(R, 2 d)``
        """
        return self.forward_with_predictions(observations)[0]

    def forward_with_predictions(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :param observations: the layout's keys with ``R = B * N`` rows, teams contiguous (the landmark ones optional)
        :return: features ``(R, 2 d)`` and the predicted next opponent positions ``(R, M, 2)`` in each
            agent's frame at ``t`` (``None`` without the opponent graph; NaN in the slots that locality leaves out)
        """
        self_obs = observations[layout.SELF]
        allies = observations[layout.ALLIES]
        allies_mask = observations[layout.ALLIES_MASK]
        opponents_mask = observations[layout.OPPONENTS_MASK]
        rows, n_allies = allies.shape[:2]
        ally_ids = observations.get(layout.ALLIES_ID)
        if ally_ids is not None and self.team_size is None:
            raise ValueError(f"the observation has the identity keys {layout.ID_KEYS} but the extractor was built on "
                             "a space without them, which does not declare the team size")
        if ally_ids is not None and ally_ids.numel() and bool((ally_ids >= self.team_size).any()):
            raise ValueError(f"the observation names teammates beyond the team of N={self.team_size} this extractor "
                             "was built for: build the policy for that env (RGRPPO.load_for_env)")
        # Tables of every teammate (no identities) show the team size, whichever space the extractor was built on.
        n_agents = n_allies + 1 if ally_ids is None else self.team_size
        n_slots = opponents_mask.shape[1]
        if not tracing():  # a traced graph has no team key: its caller passes whole teams
            check_team_rows(observations[layout.TEAM], n_agents)
        # Dead and absent rows are zeroed so that nothing downstream can depend on their content.
        opponents = _zero_absent(observations[layout.OPPONENTS], opponents_mask)
        allies = _zero_absent(allies, allies_mask)
        # Locality: below, "the opponents" and "the teammates" are each agent's nearest ones; on a scenario no
        # larger than the limits nothing is selected and the computation is the full one.
        opponent_slots = None
        # Traced, the selection always runs: on no more entities than it keeps it only reorders them (nearest first),
        # which the permutation-invariant modules below do not see.
        if self.nearest_opponents is not None and (n_slots > self.nearest_opponents or tracing()):
            opponents, opponents_mask, opponent_slots = nearest_entities(
                opponents, opponents_mask, self.nearest_opponents
            )
        heard_mask = allies_mask
        if self.nearest_allies is not None and (n_allies > self.nearest_allies or tracing()):
            allies, allies_mask, ally_slots = nearest_entities(allies, allies_mask, self.nearest_allies)
            if ally_ids is None:
                # The communication graph: each agent hears its nearest present teammates (ally-table columns;
                # traced, the selection's padding columns come after them and are cut off).
                heard = th.zeros_like(heard_mask)
                if tracing():
                    heard = F.pad(heard, (0, self.nearest_allies))
                heard_mask = heard.scatter(1, ally_slots, allies_mask)[:, :n_allies]
            else:
                ally_ids = th.gather(ally_ids, 1, ally_slots)
        if ally_ids is not None:
            heard_mask = heard_from_identities(ally_ids, allies_mask, n_agents)

        h_a = self.agent_graph(self_obs if self.self_position else self_obs[:, 2:], opponents, opponents_mask)
        predictions = None
        if self.opponent_graph:
            agents = th.cat([self_as_entity(self_obs, self.entity_dim)[:, None], allies], dim=1)
            agents_mask = th.cat([allies_mask.new_ones(rows, 1), allies_mask], dim=1)  # (R, 1 + allies), also N = 1
            h_opp = self.relation_graph(agents, agents_mask, opponents, opponents_mask)
            predictions = None if tracing() else self.predictor(h_opp, opponents)  # a traced graph only acts
            if opponent_slots is not None and predictions is not None:
                predictions = predictions.new_full((rows, n_slots, predictions.shape[-1]), float("nan")).scatter(
                    1, opponent_slots[..., None].expand_as(predictions), predictions
                )
            # The LSTM reads the opponents nearest-first (so the model does not depend on their slot order); the
            # predictions above stay in slot order, so the target of slot j at t (its position at t + 1) is still
            # opponent j's. Selected opponents already come alive first, nearest first.
            order_key = None
            if opponent_slots is None:
                order_key = opponents[..., 0].square() + opponents[..., 1].square()
            fused = [h_a, self.opponent_lstm(h_opp, opponents_mask, order_key)]
        else:
            fused = [h_a]
        if self.landmarks:
            # h^a = [h^o, h_i]: the agent's own encoding h_i is the landmark attention's query.
            fused.append(self._landmark_summary(observations, h_a[:, self.hidden_dim :]))
        m = self.fusion(th.cat(fused, dim=-1) if len(fused) > 1 else h_a)

        n_teams = rows // n_agents
        if tracing():  # ONNX reads a zero in a reshape as "keep this axis": a lone agent's table goes padded
            heard = F.pad(heard_mask, (0, 1)).reshape(n_teams, n_agents, n_agents)[..., :n_allies]
        else:
            heard = heard_mask.reshape(n_teams, n_agents, n_agents - 1)
        neighbours = neighbour_matrix(
            heard,
            self_obs[:, :2].reshape(n_teams, n_agents, 2),
            self.comm_range,
        )
        h_c = self.communication(m.reshape(n_teams, n_agents, -1), neighbours).reshape(rows, -1)
        return th.cat([m, h_c], dim=-1), predictions
