"""MoDiff network: module shapes, the T5 relative position bias, per-row independence."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from model.nn.config import ModelConfig, get_preset
from model.nn.layers import (
    CrossAttention, DecoderLayer, EncoderLayer, RelativePositionBias, SelfAttention, TransformerStack,
    relative_position_bucket, sinusoidal_embedding,
)
from model.nn.network import Denoiser, LSTMEncoder, MoDiff, TransformerEncoder

P = 45


def tiny(**changes) -> ModelConfig:
    return dataclasses.replace(get_preset("tiny").model, pose_dim=P, **changes)


def inputs(cfg: ModelConfig, B: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    Th, Tp = cfg.history_frames, cfg.horizon_frames
    return (torch.randn(B, Th, P, generator=g), torch.randn(B, Th + Tp, 3, generator=g),
            torch.randn(B, Tp, P, generator=g), torch.randint(1, 21, (B,), generator=g))


# ---------------------------------------------------------------------------------- shapes


def test_layer_shapes():
    B, L, M, D, H = 2, 7, 11, 16, 4
    x, mem = torch.randn(B, L, D), torch.randn(B, M, D)
    bias = torch.randn(H, L, L)
    assert SelfAttention(D, H, 0.0)(x, bias).shape == (B, L, D)
    ca = CrossAttention(D, H, 0.0)
    k, v = ca.project_kv(mem)
    assert k.shape == v.shape == (B, H, M, D // H)
    assert ca(x, k, v, torch.randn(H, L, M)).shape == (B, L, D)
    assert EncoderLayer(D, H, 32, 0.0)(x, bias).shape == (B, L, D)
    assert DecoderLayer(D, H, 32, 0.0)(x, k, v, bias, None).shape == (B, L, D)
    assert TransformerStack(2, D, H, 32, 0.0, torch.arange(L), 8, 16)(x).shape == (B, L, D)
    assert sinusoidal_embedding(torch.tensor([1, 50, 100]), 8).shape == (3, 8)


@pytest.mark.parametrize("horizon", [10, 4])
def test_network_shapes(horizon):
    cfg = tiny(horizon_frames=horizon)
    Th, Tp, D, H = cfg.history_frames, cfg.horizon_frames, cfg.width, cfg.heads
    motion, control, y_s, step = inputs(cfg)
    enc = TransformerEncoder(cfg)
    memory = enc(motion, control)
    M = 2 * Th + Tp
    assert memory.shape == (3, M, D)
    lstm = LSTMEncoder(cfg)
    assert lstm(motion, control).shape == (3, Th + Tp, D)
    dec = Denoiser(cfg, enc.memory_positions)
    k, v = dec.project_memory(memory)
    assert k.shape == v.shape == (3, cfg.decoder_layers, H, M, D // H)
    assert dec(y_s, step, k, v).shape == (3, Tp, P)
    for encoder in ("transformer", "lstm"):
        model = MoDiff(dataclasses.replace(cfg, encoder=encoder))
        ctx = model.encode(motion, control)
        assert set(ctx) == set(MoDiff.CONTEXT_NAMES)
        assert model(motion, control, y_s, step).shape == (3, Tp, P)


def test_paper_preset_sizes():
    """The paper's widths: 256 wide, 4 heads, 2 + 2 + 6 encoder and 3 decoder layers, PyTorch's
    standard encoder layer (FF 2048, post-norm: no final layer norm on a stack)."""
    cfg = get_preset("paper").model
    assert (cfg.width, cfg.heads, cfg.ff_width) == (256, 4, 2048)
    assert (cfg.motion_layers, cfg.control_layers, cfg.cross_layers, cfg.decoder_layers) == (2, 2, 6, 3)
    assert cfg.history_frames == 10
    model = MoDiff(dataclasses.replace(cfg, pose_dim=63))
    assert len(model.encoder.motion.layers) == 2 and len(model.encoder.control.layers) == 2
    assert len(model.encoder.cross.layers) == 6 and len(model.denoiser.layers) == 3
    n_enc = sum(p.numel() for p in model.encoder.parameters())
    D, F = 256, 2048
    per_layer = (4 * D * D + 4 * D) + (2 * D * F + F + D) + 4 * D  # attention, feed-forward, two norms
    inputs = (63 * D + D) + (3 * D + D) + 2 * D  # motion and control projections, modality embedding
    t5 = 3 * 32 * 4  # one relative-bias table (32 buckets x 4 heads) per stack
    assert n_enc == 10 * per_layer + inputs + t5  # 13.2 M


def test_config_validation():
    with pytest.raises(ValueError, match="encoder"):
        ModelConfig(encoder="gru")
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(width=30, heads=4)


# ------------------------------------------------------------------------------- T5 bias


def test_bucket_reference_values():
    """Values of T5's bidirectional bucketing (num_buckets 32, max_distance 128)."""
    rel = torch.tensor([0, -1, 1, -7, 7, -8, 8, -20, 20, -127, 127, -200, 200, -10000])
    want = torch.tensor([0, 1, 17, 7, 23, 8, 24, 10, 26, 15, 31, 15, 31, 15])
    assert torch.equal(relative_position_bucket(rel, 32, 128), want)


@pytest.mark.parametrize("num_buckets,max_distance", [(32, 128), (32, 64), (8, 16)])
def test_bucket_properties(num_buckets, max_distance):
    rel = torch.arange(-300, 301)
    b = relative_position_bucket(rel, num_buckets, max_distance)
    half, exact = num_buckets // 2, num_buckets // 4
    assert b.min() >= 0 and b.max() < num_buckets
    neg, pos = b[rel < 0], b[rel > 0]
    assert neg.max() < half <= pos.min()  # the two directions never share a bucket
    assert b[rel == 0].item() == 0
    # exact buckets for small distances, monotone growth with distance, saturation
    d = torch.arange(0, exact)
    assert torch.equal(relative_position_bucket(-d, num_buckets, max_distance), d)
    assert torch.equal(relative_position_bucket(d[1:], num_buckets, max_distance), half + d[1:])
    assert torch.all(torch.diff(relative_position_bucket(torch.arange(0, 301), num_buckets, max_distance)) >= 0)
    assert torch.all(torch.diff(relative_position_bucket(-torch.arange(0, 301), num_buckets, max_distance)) >= 0)
    far = relative_position_bucket(torch.tensor([max_distance, 5 * max_distance]), num_buckets, max_distance)
    assert far.tolist() == [num_buckets - 1, num_buckets - 1]


def test_bias_depends_only_on_relative_position():
    torch.manual_seed(0)
    q, k = torch.arange(10, 20), torch.arange(0, 30)
    rpb = RelativePositionBias(4, q, k, 32, 64)
    bias = rpb()  # (H, Lq, Lk)
    assert bias.shape == (4, 10, 30)
    for i in range(10):
        for j in range(30):
            rel = int(k[j] - q[i])
            want = rpb.embedding.weight[relative_position_bucket(torch.tensor(rel), 32, 64)]  # (H,)
            assert torch.equal(bias[:, i, j], want)
    # translating every position leaves the bias unchanged
    shifted = RelativePositionBias(4, q + 7, k + 7, 32, 64)
    shifted.load_state_dict(rpb.state_dict())
    assert torch.equal(shifted(), bias)


def test_bias_shared_per_stack_and_time_aligned():
    """One bias table per stack (shared by its layers); motion/control tokens of a frame share a position."""
    cfg = tiny(motion_layers=2, control_layers=2, cross_layers=3, decoder_layers=2)
    model = MoDiff(cfg)
    biases = [n for n, m in model.named_modules() if isinstance(m, RelativePositionBias)]
    assert sorted(biases) == sorted([
        "encoder.motion.bias", "encoder.control.bias", "encoder.cross.bias", "denoiser.self_bias", "denoiser.cross_bias",
    ])
    for layer in list(model.encoder.cross.layers) + list(model.denoiser.layers):
        assert not any(isinstance(m, RelativePositionBias) for m in layer.modules())
    Th, Tp = cfg.history_frames, cfg.horizon_frames
    pos = model.encoder.memory_positions
    assert torch.equal(pos, torch.cat([torch.arange(Th), torch.arange(Th + Tp)]))
    # future token j is frame T_h + j: relative position 0 to its own control token (bucket 0)
    cross = model.denoiser.cross_bias.buckets  # (T_p, M)
    for j in range(Tp):
        assert cross[j, Th + Th + j].item() == 0
        assert cross[j, Th - 1].item() == relative_position_bucket(torch.tensor(-(j + 1)), cfg.rel_buckets,
                                                                 cfg.rel_max_distance).item()
    # every layer of the cross-modal stack sees the very same bias tensor
    seen = []
    hooks = [l.register_forward_hook(lambda m, a, o: seen.append(a[1])) for l in model.encoder.cross.layers]
    motion, control, _, _ = inputs(cfg)
    model.encoder(motion, control)
    for h in hooks:
        h.remove()
    assert len(seen) == 3 and all(s is seen[0] for s in seen)


def test_bias_gets_gradient_from_every_layer():
    cfg = tiny(cross_layers=2)
    model = MoDiff(cfg)
    motion, control, y_s, step = inputs(cfg)
    model(motion, control, y_s, step).square().mean().backward()
    for name in ("encoder.motion.bias", "encoder.control.bias", "encoder.cross.bias", "denoiser.self_bias",
                 "denoiser.cross_bias"):
        g = model.get_submodule(name).embedding.weight.grad
        assert g is not None and g.abs().sum() > 0, name


# -------------------------------------------------------------------------------- behaviour


@pytest.mark.parametrize("encoder", ["transformer", "lstm"])
def test_rows_are_independent_and_steps_per_row(encoder):
    """Row b's eps depends only on row b (any batch mix), and each row uses its own step."""
    torch.manual_seed(0)
    cfg = tiny(encoder=encoder)
    model = MoDiff(cfg).eval()
    motion, control, y_s, step = inputs(cfg, B=4)
    step = torch.tensor([1, 7, 13, 20])
    with torch.no_grad():
        full = model(motion, control, y_s, step)
        for b in range(4):
            one = model(motion[b : b + 1], control[b : b + 1], y_s[b : b + 1], step[b : b + 1])
            torch.testing.assert_close(one[0], full[b], atol=1e-5, rtol=1e-5)
        other = model(motion, control, y_s, torch.tensor([2, 7, 13, 20]))
    assert not torch.allclose(other[0], full[0]) and torch.allclose(other[1:], full[1:])


def test_output_depends_on_motion_control_and_step():
    torch.manual_seed(0)
    cfg = tiny()
    model = MoDiff(cfg).eval()
    motion, control, y_s, step = inputs(cfg, B=2)
    with torch.no_grad():
        base = model(motion, control, y_s, step)
        assert not torch.allclose(model(motion + 1, control, y_s, step), base)
        c2 = control.clone()
        c2[:, -1] += 1  # the last future control reaches every future token through the cross-modal stack
        assert not torch.allclose(model(motion, c2, y_s, step), base)
        assert not torch.allclose(model(motion, control, y_s, step % 20 + 1), base)


def test_sinusoidal_embedding_values():
    e = sinusoidal_embedding(torch.tensor([0, 3]), 4)
    torch.testing.assert_close(e[0], torch.tensor([0.0, 0.0, 1.0, 1.0]))
    torch.testing.assert_close(e[1], torch.tensor([math.sin(3), math.sin(3 / 100), math.cos(3), math.cos(3 / 100)]))


def test_paper_preset_layers_are_pytorchs_standard_encoder_layer():
    """The paper: "the standard Transformer encoder in PyTorch" (post-norm, ReLU, FF 2048) with the
    T5 bias added to the attention logits. Without the bias our layer is nn.TransformerEncoderLayer."""
    from model.nn.config import get_preset
    from model.nn.layers import EncoderLayer

    cfg = get_preset("paper")
    m, t = cfg.model, cfg.train
    assert (m.norm_first, m.activation, m.ff_width, m.width, m.heads) == (False, "relu", 2048, 256, 4)
    assert t.grad_clip == 0.0 and t.lr == 5e-5 and t.batch_size == 64 and t.epochs == 1000
    assert cfg.diffusion.prediction == "eps" and cfg.diffusion.schedule.steps == 100
    torch.manual_seed(0)
    ours = EncoderLayer(m.width, m.heads, m.ff_width, 0.0, norm_first=False, activation="relu").eval()
    ref = torch.nn.TransformerEncoderLayer(m.width, m.heads, dropout=0.0, batch_first=True).eval()
    assert ref.linear1.out_features == m.ff_width and not ref.norm_first  # PyTorch's defaults
    with torch.no_grad():
        ref.self_attn.in_proj_weight.copy_(ours.attn.qkv.weight)
        ref.self_attn.in_proj_bias.copy_(ours.attn.qkv.bias)
        ref.self_attn.out_proj.weight.copy_(ours.attn.out.weight)
        ref.self_attn.out_proj.bias.copy_(ours.attn.out.bias)
        for a, b in ((ref.linear1, ours.ff.net[0]), (ref.linear2, ours.ff.net[3]), (ref.norm1, ours.norm1),
                     (ref.norm2, ours.norm2)):
            a.weight.copy_(b.weight)
            a.bias.copy_(b.bias)
        x = torch.randn(3, 7, m.width)
        torch.testing.assert_close(ours(x, None), ref(x), atol=1e-5, rtol=1e-5)
