"""The HiVT-style backbone with a multimodal Laplace decoder and a reconstruction head.

Plain PyTorch, dense masked attention. The layout follows HiVT (agent–agent attention per
time step, a temporal transformer per agent, agent–lane attention, global interaction,
an MLP decoder) with the changes that make it train on a 2-core CPU:

* time is patched: 5 steps (0.5 s) form one token, so the temporal transformer sees 10
  tokens instead of 50 and agent–agent attention runs at 10 instants instead of 50;
* pairwise geometry enters attention as additive key/value terms linear in a handful of
  relative features (QCNet's relative positional embedding without the Fourier MLP), so no
  MLP runs per agent pair;
* every agent works in its own frame at the current step, so the model is invariant to
  translation and rotation of the scene.

Missing patches are replaced by a learned padding token and masked out of attention; a
patch that is partly visible carries per-step validity flags, never zeros posing as data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model.features import HISTORY_FEATURES, NUM_AGENT_TYPES, NUM_LANE_FLAGS, Batch
from model.scene import NUM_FUTURE, NUM_HISTORY, TIME_STEP, ObjectType


@dataclass(frozen=True)
class NetworkConfig:
    hidden: int = 64
    heads: int = 4
    patch: int = 5  # history steps per temporal token
    temporal_layers: int = 2
    global_layers: int = 2
    modes: int = 6
    dropout: float = 0.1
    local_radius_m: float = 50.0  # agent–agent and agent–lane attention range
    # "refine": proposals, then refined modes that are re-scored with their trajectory in
    # view (QCNet's two stages); "single": one pass, scored from the mode query alone
    decoder: str = "refine"
    type_scales: bool = True  # per-type learned scale of the motion residual and spread
    temperature: float = 1.0  # mode logits are divided by it; fitted on val after training

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder {self.decoder!r}: choose from {DECODERS}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> NetworkConfig:
        """The config a checkpoint recorded; fields it predates take the design it was
        trained with (one scoring pass, no type scales), not today's defaults."""
        return cls(**{**LEGACY_FIELDS, **values})


DECODERS = ("refine", "single")
LEGACY_FIELDS = {"decoder": "single", "type_scales": False, "temperature": 1.0}


@dataclass
class Output:
    loc: torch.Tensor  # (B, A, K, 60, 2) agent frame, relative to the current position
    scale: torch.Tensor  # (B, A, K, 60, 2) Laplace scale
    logits: torch.Tensor  # (B, A, K)
    h_a: torch.Tensor  # (B, A, D) agent (history + interaction) encodings
    h_m: torch.Tensor  # (B, A, D) map encodings (agent–lane attention output)
    h_f: torch.Tensor  # (B, A, K, D) fused mode features (of the refined modes)
    proposal_loc: torch.Tensor | None = None  # (B, A, K, 60, 2) before refinement
    recon_loc: torch.Tensor | None = None  # (B, A, K, 50, 2) history in the agent frame
    recon_scale: torch.Tensor | None = None
    recon_logits: torch.Tensor | None = None


EDGE_FEATURES = 7  # rel x, rel y, distance, cos dθ, sin dθ, neighbour vx, vy (centre frame)
LANE_EDGE_FEATURES = 5  # rel x, rel y, distance, lane vector x, y (agent frame)


class RelativeAttention(nn.Module):
    """Multi-head attention from targets to sources with additive edge terms:
    score_ij = q_i·(k_j + W_k e_ij), message_i = Σ_j α_ij (v_j + W_v e_ij), gated into the
    target (HiVT's update), then a feed-forward block. Pre-norm, residual.

    The edge terms are linear in the few edge features, so they are applied after the
    pairwise reduction: q_i·W_k e_ij = (W_kᵀ q_i)·e_ij and Σ_j α_ij W_v e_ij = W_v Σ_j α_ij e_ij.
    No (N, M, D) tensor is ever built, which makes pairwise attention cost O(N·M·E), not
    O(N·M·D). (A key bias would add the same constant to every score of a row, which
    softmax ignores, so the edge keys have none.)
    """

    def __init__(self, hidden: int, heads: int, edge_features: int, dropout: float):
        super().__init__()
        self.heads, self.dim = heads, hidden // heads
        self.norm_q = nn.LayerNorm(hidden)
        self.norm_kv = nn.LayerNorm(hidden)
        self.q = nn.Linear(hidden, hidden)
        self.kv = nn.Linear(hidden, 2 * hidden)
        self.edge_k = nn.Parameter(torch.randn(edge_features, heads, hidden // heads) * 0.1)
        self.edge_v = nn.Linear(edge_features, hidden)
        self.gate = nn.Linear(2 * hidden, hidden)
        self.self_proj = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, hidden)
        self.norm_ff = nn.LayerNorm(hidden)
        self.ff = nn.Sequential(
            nn.Linear(hidden, 4 * hidden), nn.ReLU(), nn.Dropout(dropout),
            nn.Linear(4 * hidden, hidden),
        )  # fmt: skip
        self.drop = nn.Dropout(dropout)

    def forward(
        self, target: torch.Tensor, source: torch.Tensor, edges: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """target (..., N, D), source (..., M, D), edges (..., N, M, E), mask (..., N, M) bool
        (True = attend). Rows with no True entry get no message."""
        *lead, n, d = target.shape
        m = source.shape[-2]
        h, c = self.heads, self.dim
        e = edges.shape[-1]
        x = self.norm_q(target)
        q = self.q(x).view(*lead, n, h, c) * (1.0 / math.sqrt(c))
        k, v = self.kv(self.norm_kv(source)).view(*lead, m, 2, h, c).unbind(-3)
        # scores are laid out (..., N, H, M), so that both edge terms are batched matmuls
        # over the targets with no transposed copy of the pairs
        q_edge = torch.einsum("...nhc,ehc->...nhe", q, self.edge_k)
        scores = torch.einsum("...nhc,...mhc->...nhm", q, k)
        scores = scores + q_edge @ edges.transpose(-1, -2)
        allowed = mask.unsqueeze(-2)  # broadcast over heads
        # a finite "minus infinity": a row with no source stays finite, and is zeroed below
        scores = scores + torch.where(allowed, 0.0, -1e30)
        alpha = torch.softmax(scores, dim=-1) * allowed
        msg = torch.einsum("...nhm,...mhc->...nhc", alpha, v)
        edge_sum = alpha @ edges  # (..., N, H, E)
        w = self.edge_v.weight.view(h, c, e)
        msg = msg + torch.einsum("...nhe,hce->...nhc", edge_sum, w)
        msg = msg + self.edge_v.bias.view(h, c) * alpha.sum(-1, keepdim=True)
        msg = msg.reshape(*lead, n, d)
        gate = torch.sigmoid(self.gate(torch.cat([msg, x], dim=-1)))
        update = msg + gate * (self.self_proj(x) - msg)
        y = target + self.drop(self.out(update))
        return y + self.drop(self.ff(self.norm_ff(y)))


def pair_geometry(
    pos: torch.Tensor,
    head: torch.Tensor,
    source_pos: torch.Tensor,
    source_head: torch.Tensor,
    source_vel: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Edge features of every (centre i, neighbour j) pair in i's frame, and distances.

    pos (..., N, 2), head (..., N) of the centres; source_pos (..., M, 2), source_head (..., M),
    source_vel (..., M, 2) of the neighbours → (..., N, M, 7), (..., N, M)."""
    rel = source_pos.unsqueeze(-3) - pos.unsqueeze(-2)  # [i, j] = p_j - p_i
    c, s = torch.cos(head).unsqueeze(-1), torch.sin(head).unsqueeze(-1)  # per centre i
    cj, sj = torch.cos(source_head).unsqueeze(-2), torch.sin(source_head).unsqueeze(-2)
    rx = c * rel[..., 0] + s * rel[..., 1]
    ry = c * rel[..., 1] - s * rel[..., 0]
    vx = source_vel[..., 0].unsqueeze(-2)
    vy = source_vel[..., 1].unsqueeze(-2)
    dist = torch.sqrt(rx * rx + ry * ry + 1e-6)
    # cos and sin of θj - θi from the agents' own, not one transcendental per pair
    feats = torch.stack(
        [rx, ry, dist, (cj * c + sj * s) * 10.0, (sj * c - cj * s) * 10.0,
         c * vx + s * vy, c * vy - s * vx], dim=-1,
    ) * 0.1  # fmt: skip
    return feats, dist


def gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows of each scene: x (B, R, ...), index (B, *I) into R (-1 = padding, read as row 0:
    mask it) → (B, *I, ...)."""
    b, r = x.shape[0], x.shape[1]
    flat = index.clamp(min=0).reshape(b, -1) + torch.arange(b, device=x.device).unsqueeze(1) * r
    rows = x.reshape(b * r, *x.shape[2:]).index_select(0, flat.reshape(-1))
    return rows.view(*index.shape, *x.shape[2:])


def scatter_blocks(x: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
    """Block outputs (B, N, S, ...) back to the agents (B, A, ...) by ``Batch.agent_slot``."""
    return gather(x.flatten(1, 2), slot)


# Typical motion of each agent type relative to a car's: the initial per-type scale of the
# learned residual and spread (learned from there), so that a pedestrian does not start as a
# slow car. Indexed by ObjectType; types not listed move like vehicles.
TYPE_MOTION_SCALE = {
    ObjectType.PEDESTRIAN: 0.25,
    ObjectType.CYCLIST: 0.5,
    ObjectType.MOTORCYCLIST: 0.8,
    ObjectType.RIDERLESS_BICYCLE: 0.25,
    ObjectType.STATIC: 0.25,
}


class ModeDecoder(nn.Module):
    """K modes of ``steps`` 2-D Laplace outputs (location, scale) plus mode logits.

    Locations are a kinematic prior (constant velocity from the current step, the same for
    every mode) plus a learned residual accumulated over time from per-step increments. The
    prior gives an agent seen for a single step a sensible answer from its velocity alone,
    and the increments keep the regression targets at the scale of one step (about a metre)
    instead of the tens of metres of a 6 s displacement. ``reverse`` accumulates from the
    last step backwards (the reconstruction head: the current position is known exactly).

    With ``refine`` the first pass only proposes; each proposal (detached) is embedded and
    fused back into its mode query, which predicts a correction, the spread and the mode's
    score. The score thus sees the trajectory it rates (QCNet's proposal and refinement):
    a score made from the query alone must guess where its mode will land.
    """

    def __init__(self, hidden: int, modes: int, steps: int, reverse: bool = False,
                 refine: bool = False):  # fmt: skip
        super().__init__()
        self.modes, self.steps, self.reverse = modes, steps, reverse
        self.mode_embed = nn.Parameter(torch.randn(modes, hidden) * 0.1)
        self.fuse = nn.Sequential(
            nn.Linear(2 * hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(),
            nn.Linear(hidden, hidden),
        )  # fmt: skip
        self.loc = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, steps * 2))
        self.scale = nn.Sequential(
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, steps * 2)
        )
        self.logit = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.refine = refine
        if refine:
            self.trajectory_embed = nn.Sequential(
                nn.Linear(steps * 2, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                nn.Linear(hidden, hidden),
            )  # fmt: skip
            self.refine_fuse = nn.Sequential(
                nn.Linear(2 * hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                nn.Linear(hidden, hidden),
            )  # fmt: skip
            self.refine_loc = nn.Sequential(
                nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, steps * 2)
            )

    def forward(
        self, h: torch.Tensor, prior: torch.Tensor, unit: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """h (..., D), prior (..., steps, 2), unit (..., 1) the agent type's motion scale →
        loc, scale (..., K, steps, 2), logits (..., K), fused mode features (..., K, D),
        proposal locations (..., K, steps, 2) (the same tensor as loc without refinement)."""
        *lead, d = h.shape
        modes = self.mode_embed.expand(*lead, self.modes, d)
        fused = self.fuse(torch.cat([h.unsqueeze(-2).expand_as(modes), modes], dim=-1))
        unit = unit.unsqueeze(-1).unsqueeze(-1)  # (..., 1, 1, 1) over modes, steps, x/y
        proposal = prior.unsqueeze(-3) + self._accumulate(self.loc(fused)) * unit
        loc = proposal
        if self.refine:
            # the refinement judges the proposal, it does not move it by backpropagation
            seen = (proposal.detach() / unit).flatten(-2) / 10.0
            fused = self.refine_fuse(torch.cat([fused, self.trajectory_embed(seen)], dim=-1))
            loc = proposal.detach() + self._accumulate(self.refine_loc(fused)) * unit
        spread = self.scale(fused).view(*lead, self.modes, self.steps, 2)
        scale = (F.elu(spread) + 1.0 + 1e-3) * unit
        return loc, scale, self.logit(fused).squeeze(-1), fused, proposal

    def _accumulate(self, increments: torch.Tensor) -> torch.Tensor:
        steps = increments.view(*increments.shape[:-1], self.steps, 2)
        if self.reverse:
            return torch.flip(torch.cumsum(torch.flip(steps, [-2]), dim=-2), [-2])
        return torch.cumsum(steps, dim=-2)


class TrajectoryNetwork(nn.Module):
    # buffers (register_buffer below), declared so that type checkers see tensors
    future_time: torch.Tensor
    history_time: torch.Tensor

    def __init__(self, config: NetworkConfig):
        super().__init__()
        if NUM_HISTORY % config.patch:
            raise ValueError(f"patch {config.patch} must divide {NUM_HISTORY} history steps")
        self.config = config
        d, p = config.hidden, config.patch
        self.num_patches = NUM_HISTORY // p
        self.patch_embed = nn.Sequential(
            nn.Linear(p * HISTORY_FEATURES, d), nn.LayerNorm(d), nn.ReLU(), nn.Linear(d, d),
            nn.LayerNorm(d),
        )  # fmt: skip
        self.type_embed = nn.Embedding(NUM_AGENT_TYPES, d)
        self.padding_token = nn.Parameter(torch.randn(self.num_patches, d) * 0.1)
        self.time_embed = nn.Parameter(torch.randn(self.num_patches + 1, d) * 0.1)
        self.cls_token = nn.Parameter(torch.randn(d) * 0.1)
        self.agent_agent = RelativeAttention(d, config.heads, EDGE_FEATURES, config.dropout)
        layer = nn.TransformerEncoderLayer(
            d, config.heads, 4 * d, config.dropout, batch_first=True, norm_first=True
        )
        self.temporal = nn.TransformerEncoder(
            layer, config.temporal_layers, enable_nested_tensor=False
        )
        self.temporal_norm = nn.LayerNorm(d)
        self.lane_embed = nn.Embedding(NUM_LANE_FLAGS, d)
        self.null_lane = nn.Parameter(torch.randn(d) * 0.1)
        self.agent_lane = RelativeAttention(d, config.heads, LANE_EDGE_FEATURES, config.dropout)
        self.global_layers = nn.ModuleList(
            RelativeAttention(d, config.heads, EDGE_FEATURES, config.dropout)
            for _ in range(config.global_layers)
        )
        self.global_norm = nn.LayerNorm(d)
        self.decoder = ModeDecoder(d, config.modes, NUM_FUTURE, refine=config.decoder == "refine")
        self.recon_decoder = ModeDecoder(d, config.modes, NUM_HISTORY, reverse=True)
        if config.type_scales:
            initial = torch.ones(NUM_AGENT_TYPES)
            for object_type, value in TYPE_MOTION_SCALE.items():
                initial[object_type] = value
            self.type_log_scale = nn.Parameter(initial.log())
        # time offsets of the future and history steps from "now", for the kinematic prior
        self.register_buffer(
            "future_time", torch.arange(1, NUM_FUTURE + 1, dtype=torch.float32) * TIME_STEP,
            persistent=False,
        )  # fmt: skip
        self.register_buffer(
            "history_time",
            torch.arange(-NUM_HISTORY + 1, 1, dtype=torch.float32) * TIME_STEP,
            persistent=False,
        )

    def forward(self, batch: Batch, reconstruct: bool = False) -> Output:
        h_a = self.encode_agents(batch)
        h_m = self.encode_map(batch, h_a)
        local = h_a + h_m
        h_g = self.interact(batch, local)
        velocity = current_velocity(batch)  # (B, A, 2) agent frame
        prior = velocity.unsqueeze(-2) * self.future_time.view(-1, 1)
        unit = self.motion_unit(batch)
        loc, scale, logits, h_f, proposal = self.decoder(h_g, prior, unit)
        out = Output(
            loc=loc, scale=scale, logits=logits / self.config.temperature, h_a=h_a, h_m=h_m,
            h_f=h_f, proposal_loc=proposal if self.config.decoder == "refine" else None,
        )  # fmt: skip
        if reconstruct:
            recon_prior = velocity.unsqueeze(-2) * self.history_time.view(-1, 1)
            out.recon_loc, out.recon_scale, out.recon_logits, _, _ = self.recon_decoder(
                h_g, recon_prior, unit
            )
        return out

    def motion_unit(self, batch: Batch) -> torch.Tensor:
        """(B, A, 1): each agent's type scale of the decoders' residual and spread."""
        if not self.config.type_scales:
            return batch.position.new_ones(*batch.agent_type.shape, 1)
        types = batch.agent_type.clamp(0, NUM_AGENT_TYPES - 1)
        return self.type_log_scale.exp()[types].unsqueeze(-1)

    def encode_agents(self, batch: Batch) -> torch.Tensor:
        """Patch tokens → per-patch agent–agent attention → temporal transformer → (B, A, D)."""
        b, a, t, f = batch.history.shape
        p, n = self.config.patch, self.num_patches
        valid = batch.history_valid & batch.agent_mask.unsqueeze(-1)
        patch_valid = valid.view(b, a, n, p).any(-1)  # (B, A, n)
        tokens = self.patch_embed(batch.history.view(b, a, n, p * f))
        tokens = tokens + self.type_embed(batch.agent_type).unsqueeze(2)
        tokens = torch.where(patch_valid.unsqueeze(-1), tokens, self.padding_token)

        # interaction at the last step of each patch, between agents visible then, block by
        # block: targets (B, N, n, S, ...) are a block's members, sources (B, N, n, M, ...)
        # the agents it attends to
        members, sources = batch.block_members, batch.block_agents
        last = torch.arange(p - 1, t, p, device=valid.device)

        def at_patches(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
            return gather(x, index).transpose(2, 3)

        pos = batch.position[:, :, last]  # (B, A, n, 2)
        head = batch.heading[:, :, last]
        seen = valid[:, :, last]  # (B, A, n)
        # relative geometry is measured in each centre agent's own frame at that instant
        edges, dist = pair_geometry(
            at_patches(pos, members), at_patches(head, members), at_patches(pos, sources),
            at_patches(head, sources), at_patches(batch.velocity[:, :, last], sources),
        )  # fmt: skip
        seen_t = at_patches(seen, members) & (members >= 0).unsqueeze(2)
        seen_s = at_patches(seen, sources) & (sources >= 0).unsqueeze(2)
        other = (members.unsqueeze(-1) != sources.unsqueeze(-2)).unsqueeze(2)
        near = dist <= self.config.local_radius_m
        pair_ok = seen_t.unsqueeze(-1) & seen_s.unsqueeze(-2) & near & other
        x = self.agent_agent(
            at_patches(tokens, members), at_patches(tokens, sources), edges, pair_ok
        )  # (B, N, n, S, D)
        x = scatter_blocks(x.transpose(2, 3), batch.agent_slot)  # (B, A, n, D)
        tokens = torch.where(patch_valid.unsqueeze(-1), x, tokens)

        seq = torch.cat([tokens, self.cls_token.expand(b, a, 1, -1)], dim=2) + self.time_embed
        pad = torch.cat(
            [~patch_valid, torch.zeros(b, a, 1, dtype=torch.bool, device=valid.device)], dim=2
        )
        # padded agents have no visible patch; let their rows attend to the CLS token only
        out = self.temporal(seq.view(b * a, n + 1, -1), src_key_padding_mask=pad.view(b * a, -1))
        return self.temporal_norm(out[:, -1].view(b, a, -1))

    def encode_map(self, batch: Batch, h_a: torch.Tensor) -> torch.Tensor:
        """Each agent attends to its block's lane vectors within range, in its frame →
        (B, A, D)."""
        members, lane_index = batch.block_members, batch.block_lanes  # (B, N, S), (B, N, K)
        pos_now = gather(batch.position[:, :, -1], members)  # (B, N, S, 2)
        head_now = gather(batch.heading[:, :, -1], members)
        c, s = torch.cos(head_now).unsqueeze(-1), torch.sin(head_now).unsqueeze(-1)
        start = gather(batch.lane_start, lane_index)  # (B, N, K, 2)
        rel = start.unsqueeze(2) - pos_now.unsqueeze(3)  # (B, N, S, K, 2)
        rx = c * rel[..., 0] + s * rel[..., 1]
        ry = -s * rel[..., 0] + c * rel[..., 1]
        lv = gather(batch.lane_vector, lane_index).unsqueeze(2)
        lx = c * lv[..., 0] + s * lv[..., 1]
        ly = -s * lv[..., 0] + c * lv[..., 1]
        dist = torch.sqrt(rx * rx + ry * ry + 1e-6)
        edges = torch.stack([rx / 10.0, ry / 10.0, dist / 10.0, lx / 5.0, ly / 5.0], dim=-1)
        lane_ok = gather(batch.lane_mask, lane_index) & (lane_index >= 0)
        mask = lane_ok.unsqueeze(2) & (dist <= self.config.local_radius_m)
        lanes = gather(self.lane_embed(batch.lane_flags), lane_index)  # (B, N, K, D)
        # a learned "no lane" source keeps agents without lanes nearby well defined
        b, n, _, d = lanes.shape
        lanes = torch.cat([self.null_lane.expand(b, n, 1, d), lanes], dim=2)
        edges = torch.cat([edges.new_zeros(*edges.shape[:3], 1, edges.shape[-1]), edges], dim=3)
        mask = torch.cat([mask.new_ones(*mask.shape[:3], 1), mask], dim=3)
        h = gather(h_a, members)
        return scatter_blocks(self.agent_lane(h, lanes, edges, mask) - h, batch.agent_slot)

    def interact(self, batch: Batch, local: torch.Tensor) -> torch.Tensor:
        """Global interaction among the agents present now (no radius: each block's members
        with all the agents it attends to)."""
        members, sources = batch.block_members, batch.block_agents
        present = batch.history_valid[:, :, -1] & batch.agent_mask
        pos, head = batch.position[:, :, -1], batch.heading[:, :, -1]
        edges, _ = pair_geometry(
            gather(pos, members), gather(head, members), gather(pos, sources),
            gather(head, sources), gather(batch.velocity[:, :, -1], sources),
        )  # fmt: skip
        target_ok = gather(present, members) & (members >= 0)
        source_ok = gather(present, sources) & (sources >= 0)
        mask = target_ok.unsqueeze(-1) & source_ok.unsqueeze(-2)  # includes self: never empty
        x = local
        for layer in self.global_layers:
            out = layer(gather(x, members), gather(x, sources), edges, mask)
            x = scatter_blocks(out, batch.agent_slot)
        return self.global_norm(x)


def current_velocity(batch: Batch) -> torch.Tensor:
    """Each agent's velocity at the current step in its own frame, (B, A, 2)."""
    v = batch.velocity[:, :, -1]
    heading = batch.heading[:, :, -1]
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], dim=-1)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
