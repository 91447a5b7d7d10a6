"""The MoDiff noise predictor eps_theta(y_s, s, x, c) (paper Sec. III-E) and its LSTM variant.

Token positions are real frame indices relative to the first history frame (t - T_h + 1 -> 0):
motion tokens sit at 0..T_h-1, control tokens at 0..T_h+T_p-1 (so a pose and its own control
share a position), and the future tokens y_s at T_h..T_h+T_p-1 (frames t+1..t+T_p).

    motion (B, T_h, P) --linear--> 2-layer transformer --+
                                                         +-- concat (time) -> 6-layer cross-modal
    control (B, T_h+T_p, 3) --linear--> 2-layer transf. -+        transformer -> memory (B, M, D)
    y_s (B, T_p, P) ++ step embedding --linear--> 3-layer decoder (self-attn, cross-attn to the
        memory) --> fully connected --> eps (B, T_p, P)

The encoder runs once per autoregressive step; ``Denoiser.project_memory`` turns its memory into
the per-layer cross-attention keys/values that every diffusion step reuses.

A styled model (``ModelConfig.styles``, K names) reads each frame's conditioning as [control (3),
style weights (K)]: the control linear layer takes 3 + K inputs, so a one-hot style adds a learned
embedding to the control token and a blend of one-hots (a ramp) the same blend of embeddings. With
K = 0 the modules are exactly the unstyled ones (same parameter names and shapes).
"""

from __future__ import annotations

import torch
from torch import nn

from model.nn.config import ModelConfig
from model.nn.layers import DecoderLayer, RelativePositionBias, TransformerStack, sinusoidal_embedding


class TransformerEncoder(nn.Module):
    """MoDiff's encoder: motion and control transformers, then the cross-modal transformer."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        Th, Tp, D = cfg.history_frames, cfg.horizon_frames, cfg.width
        motion_pos = torch.arange(Th)
        control_pos = torch.arange(Th + Tp)
        stack = dict(width=D, heads=cfg.heads, ff_width=cfg.ff_width, dropout=cfg.dropout,
                     num_buckets=cfg.rel_buckets, max_distance=cfg.rel_max_distance, norm_first=cfg.norm_first,
                     activation=cfg.activation)
        self.motion_in = nn.Linear(cfg.pose_dim, D)
        self.control_in = nn.Linear(cfg.control_dim + cfg.style_dim, D)  # [control, style weights] per frame
        self.motion = TransformerStack(cfg.motion_layers, positions=motion_pos, **stack)
        self.control = TransformerStack(cfg.control_layers, positions=control_pos, **stack)
        # Motion and control tokens of one frame share a position; a learned modality embedding
        # tells the cross-modal layers which is which.
        self.modality = nn.Parameter(torch.zeros(2, D))
        positions = torch.cat([motion_pos, control_pos])
        self.cross = TransformerStack(cfg.cross_layers, positions=positions, **stack)
        self.register_buffer("memory_positions", positions, persistent=False)  # (M,), M = 2 T_h + T_p

    def forward(self, motion: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """motion (B, T_h, P), control (B, T_h+T_p, 3 + K) (with the style weights) -> memory (B, M, D)."""
        m = self.motion(self.motion_in(motion)) + self.modality[0]  # (B, T_h, D)
        c = self.control(self.control_in(control)) + self.modality[1]  # (B, T_h+T_p, D)
        return self.cross(torch.cat([m, c], dim=1))  # (B, M, D)


class LSTMEncoder(nn.Module):
    """TimeGrad-style encoder: one LSTM over the T_h + T_p frames of the window.

    Frame i's input is [pose_i, control_i, 1] for history frames and [0, control_i, 0] for future
    ones (control_i with the frame's K style weights), so the hidden state at every frame
    summarises the past motion and the controls so far.
    Its outputs (B, T_h+T_p, D) are the memory the same diffusion decoder attends to.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.horizon = cfg.horizon_frames
        self.lstm = nn.LSTM(cfg.pose_dim + cfg.control_dim + cfg.style_dim + 1, cfg.width, num_layers=cfg.lstm_layers,
                            batch_first=True, dropout=cfg.dropout if cfg.lstm_layers > 1 else 0.0)
        self.norm = nn.LayerNorm(cfg.width)
        self.register_buffer("memory_positions", torch.arange(cfg.history_frames + cfg.horizon_frames), persistent=False)

    def forward(self, motion: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        B, Th, P = motion.shape
        hist = torch.cat([motion, motion.new_ones(B, Th, 1)], dim=-1)  # (B, T_h, P+1)
        future = motion.new_zeros(B, self.horizon, P + 1)  # (B, T_p, P+1)
        frames = torch.cat([torch.cat([hist, future], dim=1), control], dim=-1)  # (B, T_h+T_p, P+1+3+K)
        out, _ = self.lstm(frames)  # (B, T_h+T_p, D)
        return self.norm(out)


class Denoiser(nn.Module):
    """The diffusion decoder: y_s tokens with a step embedding, attending to the encoder memory."""

    def __init__(self, cfg: ModelConfig, memory_positions: torch.Tensor):
        super().__init__()
        Th, Tp, D = cfg.history_frames, cfg.horizon_frames, cfg.width
        self.heads = cfg.heads
        self.step_dim = cfg.step_embed_dim
        self.step_mlp = nn.Sequential(
            nn.Linear(cfg.step_embed_dim, cfg.step_embed_dim), nn.SiLU(), nn.Linear(cfg.step_embed_dim, cfg.step_embed_dim)
        )
        self.y_in = nn.Linear(cfg.pose_dim + cfg.step_embed_dim, D)
        future_pos = torch.arange(Th, Th + Tp)
        self.self_bias = RelativePositionBias(cfg.heads, future_pos, future_pos, cfg.rel_buckets, cfg.rel_max_distance)
        self.cross_bias = (
            RelativePositionBias(cfg.heads, future_pos, memory_positions, cfg.rel_buckets, cfg.rel_max_distance)
            if cfg.cross_attention_bias else None
        )
        self.layers = nn.ModuleList(DecoderLayer(D, cfg.heads, cfg.ff_width, cfg.dropout, cfg.norm_first, cfg.activation)
                                    for _ in range(cfg.decoder_layers))
        self.norm = nn.LayerNorm(D) if cfg.norm_first else nn.Identity()
        self.head = nn.Sequential(nn.Linear(D, D), nn.GELU(), nn.Linear(D, cfg.pose_dim))

    def project_memory(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-layer cross-attention keys and values: (B, M, D) -> cross_k, cross_v (B, L, H, M, Dh)."""
        kv = [layer.cross_attn.project_kv(memory) for layer in self.layers]
        return torch.stack([k for k, _ in kv], dim=1), torch.stack([v for _, v in kv], dim=1)

    def forward(self, y_s: torch.Tensor, step: torch.Tensor, cross_k: torch.Tensor, cross_v: torch.Tensor) -> torch.Tensor:
        B, Tp, _ = y_s.shape
        emb = self.step_mlp(sinusoidal_embedding(step, self.step_dim))  # (B, E)
        x = self.y_in(torch.cat([y_s, emb[:, None, :].expand(B, Tp, self.step_dim)], dim=-1))  # (B, T_p, D)
        self_bias = self.self_bias()  # (H, T_p, T_p)
        cross_bias = self.cross_bias() if self.cross_bias is not None else None  # (H, T_p, M)
        for i, layer in enumerate(self.layers):
            x = layer(x, cross_k[:, i], cross_v[:, i], self_bias, cross_bias)
        return self.head(self.norm(x))  # (B, T_p, P)


class MoDiff(nn.Module):
    """eps_theta(y_s, s, x, c): an encoder (transformer or LSTM) and the diffusion decoder.

    ``encode`` runs once per autoregressive step and returns the decoder's context;
    ``denoise`` runs once per diffusion step. ``forward`` does both (training).
    """

    CONTEXT_NAMES = ("cross_k", "cross_v")

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = TransformerEncoder(cfg) if cfg.encoder == "transformer" else LSTMEncoder(cfg)
        self.denoiser = Denoiser(cfg, self.encoder.memory_positions)

    def encode(self, motion: torch.Tensor, control: torch.Tensor,
               style: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """motion (B, T_h, P), control (B, T_h+T_p, 3), normalized, and for a styled model the
        frames' style weights (B, T_h+T_p, K) -> {cross_k, cross_v}: (B, L, H, M, Dh)."""
        K = self.cfg.style_dim
        if K:
            if style is None or style.ndim != 3 or style.shape[-1] != K:
                raise ValueError(f"style: this model takes (B, T_h+T_p, {K}) weights of {list(self.cfg.styles)}, "
                                 f"got {None if style is None else tuple(style.shape)}")
            control = torch.cat([control, style.to(control.dtype)], dim=-1)  # (B, T_h+T_p, 3 + K)
        elif style is not None:
            raise ValueError("style: this model has no styles")
        k, v = self.denoiser.project_memory(self.encoder(motion, control))
        return {"cross_k": k, "cross_v": v}

    def denoise(self, y_s: torch.Tensor, step: torch.Tensor, context: dict[str, torch.Tensor]) -> torch.Tensor:
        """y_s (B, T_p, P), step (B,) int64 in [1, S], context from ``encode`` -> eps (B, T_p, P)."""
        return self.denoiser(y_s, step, context["cross_k"], context["cross_v"])

    def forward(self, motion: torch.Tensor, control: torch.Tensor, y_s: torch.Tensor, step: torch.Tensor,
                repeat: int = 1, style: torch.Tensor | None = None) -> torch.Tensor:
        """Encode B windows once and denoise ``repeat`` samples of each: y_s and step have B * repeat
        rows, window i's samples at rows i * repeat .. (i + 1) * repeat - 1 (training). ``style``:
        (B, T_h+T_p, K) for a styled model (``encode``)."""
        context = self.encode(motion, control, style)
        if repeat > 1:
            context = {k: v.repeat_interleave(repeat, dim=0) for k, v in context.items()}
        return self.denoise(y_s, step, context)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
