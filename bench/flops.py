"""Analytic FLOP counts of MoDiff's graphs (model/nn/network.py) and of one generated frame: 2 per
multiply-accumulate of every matrix product (linear layers, attention products, LSTM gates), what
``torch.utils.flop_counter`` counts (tests/bench); elementwise work is not counted."""

from __future__ import annotations

from dataclasses import dataclass

from model.runtime.trajectory import CONTROL_DIM


@dataclass(frozen=True)
class Dims:
    """The dimensions that set the cost (a subset of model.nn.config.ModelConfig)."""

    history_frames: int = 10  # T_h
    horizon_frames: int = 10  # T_p
    pose_dim: int = 45  # P
    control_dim: int = CONTROL_DIM  # C
    width: int = 256  # D
    heads: int = 4  # H (does not change the count: heads split D)
    ff_width: int = 1024  # F
    motion_layers: int = 2
    control_layers: int = 2
    cross_layers: int = 6
    decoder_layers: int = 3
    step_embed_dim: int = 128  # E
    encoder: str = "transformer"  # or "lstm"
    lstm_layers: int = 2

    @classmethod
    def from_config(cls, model_cfg) -> "Dims":
        return cls(**{f: getattr(model_cfg, f) for f in cls.__dataclass_fields__})

    @property
    def memory_tokens(self) -> int:
        """M: tokens of the encoder memory the decoder attends to."""
        return (1 if self.encoder == "lstm" else 2) * self.history_frames + self.horizon_frames


def linear(tokens: int, d_in: int, d_out: int) -> int:
    """FLOPs of a linear layer applied to ``tokens`` rows."""
    return 2 * tokens * d_in * d_out


def attention(q_tokens: int, k_tokens: int, width: int) -> int:
    """FLOPs of softmax(Q K^T) V over all heads (heads split the width): two products."""
    return 2 * (2 * q_tokens * k_tokens * width)


def encoder_layer(tokens: int, width: int, ff: int) -> int:
    """Pre-norm self-attention + feed-forward block over ``tokens`` tokens."""
    return (linear(tokens, width, 3 * width) + attention(tokens, tokens, width) + linear(tokens, width, width)
            + linear(tokens, width, ff) + linear(tokens, ff, width))


def kv_projection(d: Dims) -> int:
    """The decoder's cross-attention keys and values of the memory, all decoder layers."""
    return d.decoder_layers * linear(d.memory_tokens, d.width, 2 * d.width)


def encoder_core(d: Dims) -> int:
    """The encoder proper (memory only), per sample."""
    Th, Tp, D, F = d.history_frames, d.horizon_frames, d.width, d.ff_width
    if d.encoder == "lstm":
        n = Th + Tp
        total, d_in = 0, d.pose_dim + d.control_dim + 1
        for _ in range(d.lstm_layers):
            total += n * (linear(1, d_in, 4 * D) + linear(1, D, 4 * D))
            d_in = D
        return total
    total = linear(Th, d.pose_dim, D) + linear(Th + Tp, d.control_dim, D)
    total += d.motion_layers * encoder_layer(Th, D, F)
    total += d.control_layers * encoder_layer(Th + Tp, D, F)
    total += d.cross_layers * encoder_layer(2 * Th + Tp, D, F)
    return total


def encoder_graph(d: Dims) -> int:
    """What encoder.onnx computes per sample: the encoder plus the K/V projection."""
    return encoder_core(d) + kv_projection(d)


def decoder_graph(d: Dims) -> int:
    """What decoder.onnx computes per sample (cross-attention K/V given, computed once per AR step)."""
    Tp, D, F, E, M = d.horizon_frames, d.width, d.ff_width, d.step_embed_dim, d.memory_tokens
    total = 2 * linear(1, E, E)  # step MLP
    total += linear(Tp, d.pose_dim + E, D)  # y_in
    per_layer = (linear(Tp, D, 3 * D) + attention(Tp, Tp, D) + linear(Tp, D, D)  # self-attention
                 + linear(Tp, D, D) + attention(Tp, M, D) + linear(Tp, D, D)  # cross-attention (q, out)
                 + linear(Tp, D, F) + linear(Tp, F, D))  # feed-forward
    total += d.decoder_layers * per_layer
    total += linear(Tp, D, D) + linear(Tp, D, d.pose_dim)  # head
    return total


def decoder_uncached(d: Dims) -> int:
    """A decoder call that projects the memory's K/V itself (no per-AR-step cache)."""
    return decoder_graph(d) + kv_projection(d)


def graph_flops(d: Dims) -> dict[str, int]:
    """Per sample: each graph, and the decoder without the K/V cache."""
    return {"encoder": encoder_graph(d), "decoder": decoder_graph(d), "decoder_uncached": decoder_uncached(d)}


def flops_per_frame(d: Dims, calls: int, frames_per_step: int, cached: bool = True) -> float:
    """FLOPs per committed frame: the encoder once and the decoder ``calls`` times per autoregressive step
    of ``frames_per_step`` frames; ``cached=False``: Algorithm 2 literally, the whole network per call."""
    if calls < 1 or frames_per_step < 1:
        raise ValueError("calls and frames_per_step must be >= 1")
    return ((1 if cached else calls) * encoder_graph(d) + calls * decoder_graph(d)) / frames_per_step


def frame_limit_fps(flops_per_frame_: float, peak_gflops: float) -> float:
    """The machine's limit in frames/s: peak FLOP rate over FLOPs per frame."""
    if flops_per_frame_ <= 0 or peak_gflops <= 0:
        raise ValueError("flops per frame and peak must be > 0")
    return peak_gflops * 1e9 / flops_per_frame_


def gflops(flops: float, seconds: float) -> float:
    return flops / seconds / 1e9 if seconds > 0 else float("nan")
