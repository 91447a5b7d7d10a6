"""Transformer building blocks with a T5 relative position bias, written out by hand.

Attention is explicit (no fused kernels) so the T5 bias is a plain additive term, export to ONNX
is clean, and the decoder's cross-attention keys and values can be computed once per
autoregressive step (``CrossAttention.project_kv``) and fed back in by the runtime.

Token positions are real frame indices (see ``network.py``): with positions fixed by T_h and
T_p, every bias table is a function of constant bucket indices, computed once at construction.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def relative_position_bucket(relative_position: torch.Tensor, num_buckets: int = 32, max_distance: int = 128) -> torch.Tensor:
    """T5's bidirectional bucketing of ``key_pos - query_pos`` (Raffel et al. 2020, Mesh TF).

    Half the buckets hold negative offsets (key before query), half non-negative. In each half,
    the first ``n // 2`` buckets are exact distances 0, 1, ...; the rest grow logarithmically up
    to ``max_distance``, beyond which every distance shares the last bucket.

    Args:
        relative_position: int tensor of any shape, key position minus query position.
    Returns:
        int64 tensor of the same shape with values in [0, num_buckets).
    """
    n = num_buckets // 2
    ret = (relative_position > 0).long() * n
    dist = relative_position.abs()
    max_exact = n // 2
    is_small = dist < max_exact
    # log-spaced buckets for distances in [max_exact, max_distance); clamp avoids log(0) warnings
    large = max_exact + (
        torch.log(dist.float().clamp(min=1) / max_exact) / math.log(max_distance / max_exact) * (n - max_exact)
    ).long()
    large = torch.clamp(large, max=n - 1)
    return ret + torch.where(is_small, dist, large)


class RelativePositionBias(nn.Module):
    """Learned per-head bias over bucketed relative positions, shared by every layer of a stack.

    Queries and keys sit at the given integer positions; the bias depends only on ``key - query``.
    """

    def __init__(self, heads: int, q_pos: torch.Tensor, k_pos: torch.Tensor, num_buckets: int, max_distance: int):
        super().__init__()
        self.embedding = nn.Embedding(num_buckets, heads)
        rel = k_pos.long()[None, :] - q_pos.long()[:, None]  # (Lq, Lk)
        self.register_buffer("buckets", relative_position_bucket(rel, num_buckets, max_distance), persistent=False)

    def forward(self) -> torch.Tensor:
        return self.embedding(self.buckets).permute(2, 0, 1)  # (H, Lq, Lk)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None, dropout: nn.Module) -> torch.Tensor:
    # q (B, H, Lq, Dh), k/v (B, H, Lk, Dh), bias (H, Lq, Lk)
    scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])  # (B, H, Lq, Lk)
    if bias is not None:
        scores = scores + bias
    return dropout(scores.softmax(dim=-1)) @ v  # (B, H, Lq, Dh)


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        B, L, D = x.shape
        qkv = self.qkv(x).reshape(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # (3, B, H, L, Dh)
        y = _attend(qkv[0], qkv[1], qkv[2], bias, self.drop)  # (B, H, L, Dh)
        return self.out(y.transpose(1, 2).reshape(B, L, D))  # (B, L, D)


class CrossAttention(nn.Module):
    """Queries from the decoder, keys/values from the encoder memory (projected once per AR step)."""

    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.drop = nn.Dropout(dropout)

    def project_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of the memory: (B, M, D) -> two (B, H, M, Dh)."""
        B, M, D = memory.shape
        kv = self.kv(memory).reshape(B, M, 2, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # (2, B, H, M, Dh)
        return kv[0], kv[1]

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        B, L, D = x.shape
        q = self.q(x).reshape(B, L, self.heads, D // self.heads).transpose(1, 2)  # (B, H, L, Dh)
        y = _attend(q, k, v, bias, self.drop)
        return self.out(y.transpose(1, 2).reshape(B, L, D))  # (B, L, D)


ACTIVATIONS = {"gelu": nn.GELU, "relu": nn.ReLU}


class FeedForward(nn.Module):
    def __init__(self, width: int, ff_width: int, dropout: float, activation: str = "gelu"):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(width, ff_width), ACTIVATIONS[activation](), nn.Dropout(dropout), nn.Linear(ff_width, width)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class EncoderLayer(nn.Module):
    """Self-attention + feed-forward block, pre-norm (``norm_first``, trains stably at the cpu
    preset's lr) or post-norm (``nn.TransformerEncoderLayer``'s default, the paper's)."""

    def __init__(self, width: int, heads: int, ff_width: int, dropout: float, norm_first: bool = True,
                 activation: str = "gelu"):
        super().__init__()
        self.norm_first = norm_first
        self.norm1 = nn.LayerNorm(width)
        self.attn = SelfAttention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.ff = FeedForward(width, ff_width, dropout, activation)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if self.norm_first:
            x = x + self.drop(self.attn(self.norm1(x), bias))  # (B, L, D)
            return x + self.drop(self.ff(self.norm2(x)))
        x = self.norm1(x + self.drop(self.attn(x, bias)))
        return self.norm2(x + self.drop(self.ff(x)))


class DecoderLayer(nn.Module):
    """Self-attention over y_s tokens, cross-attention to the memory, feed-forward; pre- or post-norm."""

    def __init__(self, width: int, heads: int, ff_width: int, dropout: float, norm_first: bool = True,
                 activation: str = "gelu"):
        super().__init__()
        self.norm_first = norm_first
        self.norm1 = nn.LayerNorm(width)
        self.self_attn = SelfAttention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.cross_attn = CrossAttention(width, heads, dropout)
        self.norm3 = nn.LayerNorm(width)
        self.ff = FeedForward(width, ff_width, dropout, activation)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, self_bias: torch.Tensor | None, cross_bias: torch.Tensor | None
    ) -> torch.Tensor:
        if self.norm_first:
            x = x + self.drop(self.self_attn(self.norm1(x), self_bias))  # (B, T_p, D)
            x = x + self.drop(self.cross_attn(self.norm2(x), k, v, cross_bias))
            return x + self.drop(self.ff(self.norm3(x)))
        x = self.norm1(x + self.drop(self.self_attn(x, self_bias)))
        x = self.norm2(x + self.drop(self.cross_attn(x, k, v, cross_bias)))
        return self.norm3(x + self.drop(self.ff(x)))


class TransformerStack(nn.Module):
    """``layers`` encoder layers at fixed token positions, one relative bias shared by all of them."""

    def __init__(self, layers: int, width: int, heads: int, ff_width: int, dropout: float, positions: torch.Tensor,
                 num_buckets: int, max_distance: int, norm_first: bool = True, activation: str = "gelu"):
        super().__init__()
        self.bias = RelativePositionBias(heads, positions, positions, num_buckets, max_distance)
        self.layers = nn.ModuleList(EncoderLayer(width, heads, ff_width, dropout, norm_first, activation)
                                    for _ in range(layers))
        # a pre-norm stack ends with a layer norm; a post-norm one is normalized already (as nn.TransformerEncoder)
        self.norm = nn.LayerNorm(width) if norm_first else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bias = self.bias()  # (H, L, L), computed once for the whole stack
        for layer in self.layers:
            x = layer(x, bias)
        return self.norm(x)  # (B, L, D)


def sinusoidal_embedding(steps: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Transformer sinusoidal embedding of diffusion steps: (B,) int -> (B, dim) float32."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=steps.device) / half)
    args = steps.to(torch.float32)[:, None] * freqs[None, :]  # (B, half)
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)

