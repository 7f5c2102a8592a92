"""The building blocks of the CPF-RGR features extractor, one job per module.

Every module works on batched tensors and masks; there is no Python loop over agents or opponents.
Shapes use ``R`` for agent rows (one row per agent and time step), ``B`` for teams, ``N`` for the team
size, ``M`` for opponent slots, ``F_s`` / ``F_e`` for the self / entity features and ``d`` for the
hidden size. Masks are float or bool tensors with 1 / True for a present entity.
"""

from __future__ import annotations

import math

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_rgr import kernels, layout


def tracing() -> bool:
    """Whether the modules are being traced into a graph (``torch.onnx.export``, :mod:`sb3_rgr.export`): every
    module then takes its general path, the one whose result does not depend on a fast path chosen by the values
    (all opponents alive) or the sizes (no more entities than the locality keeps) of the traced example."""
    return th.jit.is_tracing()


def masked_softmax(scores: th.Tensor, mask: th.Tensor, dim: int = -1) -> th.Tensor:
    """Softmax of ``scores`` over ``dim`` restricted to ``mask``.

    Masked entries get weight exactly 0, and a slice with no valid entry gets all-zero weights
    (instead of the NaN of a softmax over only ``-inf``), so a team whose opponents are all dead
    aggregates to zero and stays finite in the forward and the backward pass.

    :param scores: attention logits
    :param mask: same shape as ``scores`` (or broadcastable), nonzero where the entry is valid
    :param dim: dimension to normalise over
    """
    # Written out rather than th.softmax: PyTorch's CPU softmax over a short last axis (2 to 20 entities
    # here) is 3-6x slower than these few element-wise kernels, forward and backward.
    mask = mask.bool()
    if not tracing() and bool(mask.all()):
        shifted = scores - scores.amax(dim=dim, keepdim=True).detach()
        weights = shifted.exp()
        return weights / weights.sum(dim=dim, keepdim=True)
    mask = mask.expand_as(scores)
    scores = scores.masked_fill(~mask, th.finfo(scores.dtype).min)
    shifted = scores - scores.amax(dim=dim, keepdim=True).detach()
    weights = shifted.exp() * mask
    return weights / weights.sum(dim=dim, keepdim=True).clamp_min(th.finfo(scores.dtype).tiny)


def nearest_entities(rows: th.Tensor, mask: th.Tensor, k: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """The ``k`` entities nearest to the agent, present ones first, nearest first (ties in slot order).

    :param rows: ``(R, K_all, F_e)`` entity rows, relative position first (``k <= K_all``)
    :param mask: ``(R, K_all)``
    :param k: how many rows to keep
    :return: the kept rows ``(R, k, F_e)``, their mask ``(R, k)`` and their slots ``(R, k)`` (int64); traced, slots
        from ``K_all`` on are absent padding rows
    """
    if tracing():
        # ONNX has no stable sort, and a top-k needs k rows: k absent rows are appended, which sort last.
        rows, mask = F.pad(rows, (0, 0, 0, k)), F.pad(mask, (0, k))
    key = (rows[..., 0].square() + rows[..., 1].square()).detach().masked_fill(~(mask > 0), float("inf"))
    if tracing():
        slots = th.topk(key, k, dim=1, largest=False, sorted=True).indices
    else:
        slots = th.argsort(key, dim=1, stable=True)[:, :k]
    return gather_rows(rows, slots), th.gather(mask, 1, slots), slots


def gather_rows(table: th.Tensor, slots: th.Tensor) -> th.Tensor:
    """``table[r, slots[r, c]]`` for every row ``r``: ``(R, K, F)`` and ``(R, k)`` int64 to ``(R, k, F)``.

    Whole rows are picked by flat index: 3x cheaper than an element-wise gather (and its scatter backward) with
    the index expanded over ``F``.
    """
    n_rows, n_entities, width = table.shape
    flat = slots + n_entities * th.arange(n_rows, device=table.device)[:, None]
    return table.reshape(n_rows * n_entities, width).index_select(0, flat.reshape(-1)).view(n_rows, -1, width)


def self_as_entity(self_obs: th.Tensor, entity_dim: int) -> th.Tensor:
    """The agent's own state as an entity row of its own frame: zero relative position, its velocity
    (``self[2:4]``, zeros when the self row has none), and zero in every further column (distance and
    direction to itself are zero; task extras are not derivable from ``self`` in general).

    :param self_obs: ``(R, F_s)``
    :return: ``(R, F_e)``
    """
    vel = self_obs[:, 2 : min(4, entity_dim)]
    return F.pad(vel, (2, entity_dim - 2 - vel.shape[1]))


def mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    """One fully connected layer with ReLU: the paper's "FC" encoders."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.ReLU())


class AgentGraphReasoning(nn.Module):
    """Agent relation graph (eq 3-5): agent ``i`` attends over its alive opponents.

    ``h_i = f(s_i)``, ``h_opp,j = g(s_opp,j)``, ``e_ij = <h_i, h_opp,j> / sqrt(d)``, ``a_ij`` the softmax
    of ``e_ij`` over the alive opponents, ``h^o_i = sum_j a_ij h_opp,j`` (zero when none is alive) and
    the agent-level representation ``h^a_i = [h^o_i, h_i]``.

    With ``distance_prior=k > 0`` the scores get a learned distance term, ``e_ij - kappa * dist_ij`` with ``kappa``
    starting at ``k``: a new model's encodings are small, so its scores start near zero and the softmax near uniform,
    and ``h^o_i`` begins as the mean over the opponents; with the term it begins weighted towards the nearest ones
    (``exp(-k * dist)``), the view the MLP baseline gets from its nearest-first slots, and the model learns how much
    of that to keep.

    :param self_dim: ``F_s``
    :param entity_dim: ``F_e``
    :param hidden_dim: ``d``
    :param distance_prior: starting ``kappa`` of the learned distance term (``0``: no term and no parameter)
    """

    def __init__(self, self_dim: int, entity_dim: int, hidden_dim: int, distance_prior: float = 0.0):
        super().__init__()
        if distance_prior < 0:
            raise ValueError(f"distance_prior must be >= 0, got {distance_prior}")
        self.agent_encoder = mlp(self_dim, hidden_dim)
        self.opponent_encoder = mlp(entity_dim, hidden_dim)
        self.scale = 1.0 / math.sqrt(hidden_dim)
        self.distance_prior = distance_prior
        # A parameter, built on the CPU as every nn.Linear's weights are and moved with the module.
        self.distance_weight = nn.Parameter(th.tensor(float(distance_prior), device="cpu")) if distance_prior else None

    @property
    def output_dim(self) -> int:
        return 2 * self.agent_encoder[0].out_features

    def forward(self, self_obs: th.Tensor, opponents: th.Tensor, opponents_mask: th.Tensor) -> th.Tensor:
        """
        :param self_obs: ``(R, F_s)``
        :param opponents: ``(R, M, F_e)``
        :param opponents_mask: ``(R, M)``
        :return: ``h^a`` of shape ``(R, 2 d)``
        """
        h_self = self.agent_encoder(self_obs)
        h_opp = self.opponent_encoder(opponents)
        # Broadcast products beat batched matmuls of (1 x d) matrices on CPU.
        scores = (h_self[:, None, :] * h_opp).sum(dim=-1) * self.scale
        if self.distance_weight is not None:
            scores = scores - self.distance_weight * opponents[..., layout.DIST]
        weights = masked_softmax(scores, opponents_mask)
        h_o = (weights[..., None] * h_opp).sum(dim=1)
        return th.cat([h_o, h_self], dim=-1)


class LandmarkAttention(nn.Module):
    """Landmark summary ``h^l_i``: agent ``i`` attends over its present landmarks in the form of eq 3-5.

    ``h_l,k = g_l(s_l,k)``, ``e_ik = <h_i, h_l,k> / sqrt(d)`` with the agent's own encoding ``h_i`` (that of
    :class:`AgentGraphReasoning`) as the query, ``a_ik`` the softmax over the present landmarks and
    ``h^l_i = sum_k a_ik h_l,k``. It is exactly zero when no landmark is present: the masked softmax gives
    all-zero weights, so fully masked landmarks contribute what no landmark table does.

    :param entity_dim: ``F_e``
    :param hidden_dim: ``d``
    """

    def __init__(self, entity_dim: int, hidden_dim: int):
        super().__init__()
        self.encoder = mlp(entity_dim, hidden_dim)
        self.scale = 1.0 / math.sqrt(hidden_dim)

    def forward(self, h_self: th.Tensor, landmarks: th.Tensor, landmarks_mask: th.Tensor) -> th.Tensor:
        """
        :param h_self: ``(R, d)`` the agents' own encodings
        :param landmarks: ``(R, L, F_e)`` with ``L >= 1``
        :param landmarks_mask: ``(R, L)``
        :return: ``h^l`` of shape ``(R, d)``
        """
        h_land = self.encoder(landmarks)
        scores = (h_self[:, None, :] * h_land).sum(dim=-1) * self.scale
        weights = masked_softmax(scores, landmarks_mask)
        return (weights[..., None] * h_land).sum(dim=1)


class OpponentGraphReasoning(nn.Module):
    """Opponent relation graph (eq 6) in agent ``i``'s frame.

    Directed edges point into every opponent ``j`` from the ``N`` agents (agent ``i`` itself and its
    teammates) and from the alive opponents, ``j`` included (the GAT self-loop, so that ``j``'s own
    state reaches its representation). Agents and opponents have separate encoders ``f_1``, ``f_2``;
    the relation score is GAT's learnable linear map of the pair,
    ``e_jk = LeakyReLU(a_t . z_j + a_s . z_k)``, normalised by a softmax over the present sources, and
    ``h_opp,j = ReLU(sum_k a_jk W z_k)``. Rows of dead opponents are computed but are masked
    everywhere downstream.

    With ``residual=True`` the opponent's own encoding is added back,
    ``h_opp,j = ReLU(sum_k a_jk W z_k + U z_j)``: a softmax over ``N + M`` sources that starts near uniform makes
    every ``h_opp,j`` nearly the same mean at first, so what tells opponent ``j`` apart (its own state, which the
    LSTM and the predictor need) would otherwise reach them only once the self-loop's weight has been learned.

    :param entity_dim: ``F_e``
    :param hidden_dim: ``d``
    :param negative_slope: slope of the LeakyReLU (GAT's 0.2)
    :param residual: add ``U z_j``
    """

    def __init__(self, entity_dim: int, hidden_dim: int, negative_slope: float = 0.2, residual: bool = False):
        super().__init__()
        self.residual = nn.Linear(hidden_dim, hidden_dim, bias=False) if residual else None
        self.agent_encoder = mlp(entity_dim, hidden_dim)
        self.opponent_encoder = mlp(entity_dim, hidden_dim)
        self.message = nn.Linear(hidden_dim, hidden_dim, bias=False)
        # GAT's attention vector a = [a_t; a_s] as one map to (target term, source term).
        self.pair_score = nn.Linear(hidden_dim, 2, bias=False)
        self.negative_slope = negative_slope

    def _encode_sources(self, agents: th.Tensor, opponents: th.Tensor) -> th.Tensor:
        """``[f_1(agents), f_2(opponents)]`` before the ReLU, as one matrix product.

        The rows ``[x, 1, 0, 0]`` (agents) and ``[0, 0, x, 1]`` (opponents) against the stacked
        ``[W_1^T; b_1; W_2^T; b_2]`` give both encoders at once, so the largest tensor of the module,
        ``(R, N + M, d)``, is written once instead of twice and then concatenated (forward) and its
        gradient is not split (backward). The two ``nn.Linear`` keep their parameters.
        """
        f_1, f_2 = self.agent_encoder[0], self.opponent_encoder[0]
        weight = th.cat([f_1.weight.t(), f_1.bias[None], f_2.weight.t(), f_2.bias[None]])  # (2 F_e + 2, d)
        width = agents.shape[-1] + 1
        agent_rows = F.pad(F.pad(agents, (0, 1), value=1.0), (0, width))
        opponent_rows = F.pad(F.pad(opponents, (0, 1), value=1.0), (width, 0))
        block = th.cat([agent_rows, opponent_rows], dim=1)  # (R, N + M, 2 F_e + 2)
        return block @ weight

    def forward(
        self,
        agents: th.Tensor,
        agents_mask: th.Tensor,
        opponents: th.Tensor,
        opponents_mask: th.Tensor,
    ) -> th.Tensor:
        """
        :param agents: ``(R, N, F_e)`` the team in agent ``i``'s frame (row 0 is agent ``i``)
        :param agents_mask: ``(R, N)``
        :param opponents: ``(R, M, F_e)``
        :param opponents_mask: ``(R, M)``
        :return: ``H^i_opp`` of shape ``(R, M, d)``
        """
        n_agents = agents.shape[1]
        z_src = th.relu(self._encode_sources(agents, opponents))  # (R, N + M, d)
        src_mask = th.cat([agents_mask, opponents_mask], dim=1)
        own = 0.0 if self.residual is None else self.residual(z_src[:, n_agents:])
        if kernels.usable(z_src):
            # Scores, softmax and aggregation in one compiled loop over the rows (sb3_rgr/kernels).
            present = src_mask.bool()
            mask = None if bool(present.all()) else present.contiguous()
            aggregated = kernels.PairAttention.apply(
                z_src, self.pair_score.weight, mask, opponents.shape[1], self.negative_slope
            )
            return th.relu(self.message(aggregated) + own)
        # a^T [z_j || z_k] splits into a target and a source term: (R, M, 1) + (R, 1, N + M); the opponents
        # are the last M sources, so one small matmul gives both terms.
        terms = self.pair_score(z_src)  # (R, N + M, 2)
        scores = terms[:, n_agents:, :1] + terms[:, None, :, 1]
        scores = F.leaky_relu(scores, self.negative_slope)
        weights = masked_softmax(scores, src_mask[:, None, :])
        # sum_k a_jk W z_k = W (sum_k a_jk z_k): the linear map runs on M rows instead of N + M.
        return th.relu(self.message(weights @ z_src) + own)


class StatePredictor(nn.Module):
    """``f_p``: next position of every opponent in agent ``i``'s frame at ``t``.

    It predicts a displacement that is added to the opponent's current relative position, so the
    network only learns the motion. The output layer starts at zero, i.e. an untrained predictor says
    "the opponent stays where it is", a sensible baseline that keeps early intrinsic rewards small.

    :param hidden_dim: ``d``
    :param pos_dim: dimension of a position (2)
    """

    def __init__(self, hidden_dim: int, pos_dim: int = 2):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, pos_dim))
        self.pos_dim = pos_dim
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, h_opp: th.Tensor, opponents: th.Tensor) -> th.Tensor:
        """
        :param h_opp: ``(R, M, d)``
        :param opponents: ``(R, M, F_e)``, relative position first
        :return: ``(R, M, pos_dim)``
        """
        return opponents[..., : self.pos_dim] + self.net(h_opp)


class OpponentLSTM(nn.Module):
    """Opponent-level representation ``h^r_i``: an LSTM over the alive opponents' rows.

    An LSTM depends on the order of its input, and slot order carries no meaning (slot ``j`` is just
    opponent ``j``), so the alive rows are fed in the order of ``order_key`` (the extractor passes each
    opponent's distance to the agent: nearest first, the order in which a pursuer cares about them) or in
    slot order when no key is given; dead rows go behind. The whole batch goes through one ``nn.LSTM``
    call, cut to the longest alive sequence of the batch; since an LSTM is causal, the output at the last
    alive row is exactly the encoding of the alive rows alone, whatever the padding behind it. It is zero
    when no opponent is alive. Only the LSTM's input is reordered: ``h_opp`` and everything computed from
    it per slot (the state predictions) keep the slot order.

    :param hidden_dim: ``d``, the input size
    :param state_dim: the LSTM's state size, that of ``h^r`` (``d`` when ``None``)
    """

    # oneDNN's CPU LSTM is the fastest for small batches but falls off a cliff beyond a few thousand
    # sequences (cache), where PyTorch's native kernel is up to 1.5x faster forward + backward.
    ONEDNN_MAX_ROWS = 4096

    def __init__(self, hidden_dim: int, state_dim: int | None = None):
        super().__init__()
        self.lstm = nn.LSTM(hidden_dim, hidden_dim if state_dim is None else state_dim, batch_first=True)

    def forward(
        self, h_opp: th.Tensor, opponents_mask: th.Tensor, order_key: th.Tensor | None = None
    ) -> th.Tensor:
        """
        :param h_opp: ``(R, M, d)``
        :param opponents_mask: ``(R, M)``
        :param order_key: ``(R, M)``, alive rows enter the LSTM by increasing key (``None``: slot order)
        :return: ``(R, state_dim)``
        """
        alive = opponents_mask.bool()
        n_alive = alive.sum(dim=1)
        all_alive = not tracing() and bool(alive.all())
        if order_key is None and all_alive:
            packed = h_opp  # nothing to compact or reorder
        else:
            # Traced: every slot, the dead ones last; the causal LSTM's output at the last alive one is the same.
            longest = h_opp.shape[1] if tracing() else max(int(n_alive.max()), 1) if n_alive.numel() else 1
            if order_key is None:
                key = (~alive).to(th.int8)
            else:
                key = order_key.detach().masked_fill(~alive, float("inf"))
            if tracing():
                # ONNX has no stable sort: the slot index breaks the ties of the dead-or-alive key, and rows that
                # tie on a distance are taken in either order.
                if order_key is None:
                    key = key * h_opp.shape[1] + th.arange(h_opp.shape[1], device=key.device)
                order = th.topk(key.float(), h_opp.shape[1], dim=1, largest=False, sorted=True).indices
            else:
                order = th.argsort(key, dim=1, stable=True)
            packed = gather_rows(h_opp, order[:, :longest])
        if h_opp.device.type != "cpu" or h_opp.shape[0] <= self.ONEDNN_MAX_ROWS:
            out, _ = self.lstm(packed)
        else:
            # Only the oneDNN switch is flipped (torch.backends.mkldnn.flags would also reset TF32 flags).
            previous = th.backends.mkldnn.set_flags(_enabled=False, _fp32_precision=None)[0]
            try:
                out, _ = self.lstm(packed)
            finally:
                th.backends.mkldnn.set_flags(_enabled=previous, _fp32_precision=None)
        if all_alive:
            return out[:, -1]
        last = (n_alive - 1).clamp(min=0)
        h_r = out[th.arange(out.shape[0], device=out.device), last]
        return h_r * (n_alive > 0)[:, None]


class OpponentMean(nn.Module):
    """Ablation of :class:`OpponentLSTM`: ``h^r_i = tanh(W mean_j H_opp_ij)`` over the alive opponents (zero when
    none is alive), order-free by construction; same signature and output size as the LSTM.

    :param hidden_dim: ``d``, the input size
    :param state_dim: the size of ``h^r`` (``d`` when ``None``)
    """

    def __init__(self, hidden_dim: int, state_dim: int | None = None):
        super().__init__()
        self.proj = nn.Linear(hidden_dim, hidden_dim if state_dim is None else state_dim)

    def forward(
        self, h_opp: th.Tensor, opponents_mask: th.Tensor, order_key: th.Tensor | None = None
    ) -> th.Tensor:
        """
        :param h_opp: ``(R, M, d)``
        :param opponents_mask: ``(R, M)``
        :param order_key: ignored (a mean has no order)
        :return: ``(R, state_dim)``
        """
        mask = opponents_mask.to(h_opp.dtype)
        n_alive = mask.sum(dim=1, keepdim=True)
        mean = (h_opp * mask[..., None]).sum(dim=1) / n_alive.clamp(min=1.0)
        return th.tanh(self.proj(mean)) * (n_alive > 0)


class TeamCommunication(nn.Module):
    """Interaction module (eq 9): transformer attention among teammates, repeated ``n_hops`` times.

    ``h^{l+1}_i = ReLU(sum_k softmax_k((W_Q h^l_i)(W_K h^l_k)^T / sqrt(d_k)) W_V h^l_k)`` over agent
    ``i``'s neighbours, with ``h^0 = m``. The same ``W_Q, W_K, W_V`` serve every hop (eq 9 has one set;
    the hops widen the receptive field). Heads split ``d`` and are concatenated.

    :param hidden_dim: ``d``
    :param n_heads: attention heads (must divide ``d``)
    :param n_hops: ``K``
    """

    def __init__(self, hidden_dim: int, n_heads: int = 1, n_hops: int = 3):
        super().__init__()
        if hidden_dim % n_heads != 0:
            raise ValueError(f"hidden_dim={hidden_dim} must be a multiple of n_heads={n_heads}")
        if n_hops < 1:
            raise ValueError(f"n_hops must be >= 1, got {n_hops}")
        self.qkv = nn.Linear(hidden_dim, 3 * hidden_dim, bias=False)
        self.n_heads = n_heads
        self.n_hops = n_hops

    def forward(self, m: th.Tensor, neighbours: th.Tensor) -> th.Tensor:
        """
        :param m: ``(B, N, d)`` the agents' fused representations
        :param neighbours: ``(B, N, N)`` bool, ``[b, i, k]`` True when ``i`` hears ``k``; the diagonal
            must be True so that every row has a neighbour
        :return: ``h^c`` of shape ``(B, N, d)``
        """
        batch, n, dim = m.shape
        heads = self.n_heads
        scale = 1.0 / math.sqrt(dim // heads)
        h = m
        if heads == 1 and kernels.usable(m):
            # One compiled loop over the teams per hop (sb3_rgr/kernels): the same maths, fewer small kernels.
            mask = None if bool(neighbours.all()) else neighbours.bool().contiguous()
            for _ in range(self.n_hops):
                h = kernels.TeamAttentionHop.apply(self.qkv(h), mask, scale)
            return h
        # Attention is written out with masked_softmax: the fused kernel's softmax over N teammates is the
        # slow short-axis CPU softmax. One head needs no head axis.
        mask = neighbours if heads == 1 else neighbours[:, None]
        for _ in range(self.n_hops):
            qkv = self.qkv(h)
            if heads == 1:
                q, k, v = qkv.chunk(3, dim=-1)
            else:
                q, k, v = qkv.view(batch, n, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
            weights = masked_softmax((q @ k.transpose(-1, -2)) * scale, mask)
            h = weights @ v
            if heads != 1:
                h = h.transpose(1, 2).reshape(batch, n, dim)
            h = th.relu(h)
        return h


def neighbour_matrix(
    allies_mask: th.Tensor,
    positions: th.Tensor | None = None,
    comm_range: float | None = None,
) -> th.Tensor:
    """Who hears whom inside each team.

    Agent ``i``'s ally rows list its teammates in agent-index order with ``i`` left out (the layout's
    convention), so ally column ``c`` of agent ``i`` is agent ``c + (c >= i)``. An agent always hears
    itself; it hears a teammate that is present and, when ``comm_range`` is set, no farther than it.

    :param allies_mask: ``(B, N, N - 1)``
    :param positions: ``(B, N, 2)`` world-frame positions (``self[:2]``), needed with ``comm_range``
    :param comm_range: communication radius, ``None`` for unlimited
    :return: ``(B, N, N)`` bool
    """
    batch, n = allies_mask.shape[:2]
    eye = th.eye(n, device=allies_mask.device) > 0  # a float identity: ONNX runtimes lack a boolean one
    padded = F.pad(allies_mask.bool(), (0, 1))
    # column of teammate k in agent i's ally table; the diagonal points at the padding column
    agent = th.arange(n, device=allies_mask.device)
    column = agent[None, :] - (agent[None, :] > agent[:, None]).long()
    column = th.where(eye, n - 1, column)
    hears = th.gather(padded, 2, column.expand(batch, n, n))
    if comm_range is not None:
        dist = th.cdist(positions, positions)
        hears = hears & (dist <= comm_range)
    return hears | eye
