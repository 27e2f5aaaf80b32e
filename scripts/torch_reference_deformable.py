#!/usr/bin/env python3
"""Writes the whole-detector Deformable DETR fixtures of fixtures/deformable/ (PyTorch, f64).

A small Deformable DETR written from the reference (fundamentalvision/Deformable-DETR
`models/deformable_detr.py`, `deformable_transformer.py`, `position_encoding.py`, as
paolotron/D3G `models/deformable_detr_graph.py` configures it: no two-stage, no box
refinement), with the sizes of `D3gConfig::tiny_deformable()`:

- backbone: the small CNN of crates/d3g-model/src/backbone.rs, channels [8, 8, 16, 16] and
  stride 32 (stem 3x3/2 conv + BN + ReLU, then per stage two basic blocks, the first with a
  1x1/2 `downsample` since every stage halves); BN in eval mode with random running stats.
  Levels: the last three stages (strides 8, 16, 32), plus one extra level.
- input_proj.{l}: Conv2d 1x1 (the extra level: 3x3 stride 2 padding 1 on the last stage)
  + GroupNorm(32, d).
- positions: the Deformable sine embedding (`cumsum - 0.5`, normalised by the last cumsum
  + 1e-6, scale 2*pi, T 10000, d/2 features per axis, y first) + `transformer.level_embed[l]`.
- encoder (post-norm): src = norm1(src + MSDA(src + pos, ref, src)); norm2(src + FFN(src));
  ref = pixel centres of every level, (x, y), times the valid ratios (all 1 here).
- decoder (post-norm): nn.MultiheadAttention on q = k = tgt + query_pos, v = tgt -> norm2;
  MSDA(tgt + query_pos, ref, memory) -> norm1; FFN -> norm3; every layer's output kept.
  query_embed (Q, 2d) = [query_pos | tgt]; ref = sigmoid(reference_points(query_pos)).
- heads, shared by every layer: class_embed (Linear d -> 98, sigmoid head), bbox_embed
  (MLP d, d, 4, 3 layers); box = sigmoid(bbox_embed(hs) + [inverse_sigmoid(ref), 0, 0]).
- MSDA: `MSDeformAttn` and its `F.grid_sample` core from scripts/torch_reference_msda.py.

Every parameter is drawn at random (no zero inits: sampling offsets of a few pixels, so
that samples leave their reference points and cross level borders; peaked attention
weights). The parameters are drawn on the float16 grid and stored as F16, the images as u8
pixels u mapped to (u - 128) / 64: both exact in f64 at a fraction of the bytes, and
everything is computed in float64. The reference
computes the sine embedding and the encoder reference points in float32: they are
computed here in float64 and rounded once to float32, the values the Rust model uses;
the reference's own float32 arithmetic is a few float32 ulps from them (printed).

The state dict is made in the reference layout (prefix `detr.` as D3G's detectron2
wrapper, `class_embed.{0..L-1}` / `bbox_embed.{0..L-1}` repeating the shared heads, BN
`num_batches_tracked`) and converted by `convert_state_dict` of
scripts/convert_pth_to_safetensors.py, which this exercises.

Files (safetensors written by hand as torch_reference_msda.py does, no safetensors package):
- detector_weights.safetensors: the converted state dict (our names), sigmoid class head.
- detector_softmax_head.safetensors: `class_embed.0.{weight,bias}` of the softmax variant
  (99 logits, the last "no object"); everything else is shared with the sigmoid model.
- detector_io.safetensors: `pixels` (2, 3, 64, 64) u8; f64 outputs of every decoder layer
  `logits` (L, B, Q, 98), `boxes` (L, B, Q, 4), `hs` (L, B, Q, d); the softmax variant's
  last-layer `softmax_logits` (B, Q, 99) (its hs and boxes are the same); the encoder
  `memory` (B, S, d), S = 8² + 4² + 2² + 1².

    /work/torchenv/bin/python scripts/torch_reference_deformable.py [out_dir]   # default fixtures/deformable
"""
import json
import math
import os
import struct
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from convert_pth_to_safetensors import ConversionError, convert_state_dict  # noqa: E402
import torch_reference_msda as msda  # noqa: E402

torch.set_default_dtype(torch.float64)
OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "deformable")

# D3gConfig::tiny_deformable()'s detector.
CHANNELS = [8, 8, 16, 16]
SMALL_STRIDE = 32
D, HEADS, ENC_LAYERS, DEC_LAYERS, FFN = 32, 4, 1, 2, 64
QUERIES, CLASSES, IMAGE = 8, 98, 64
LEVELS, ENC_POINTS, DEC_POINTS = 4, 2, 2
BATCH = 2


# --- backbone --------------------------------------------------------------------------

class BasicBlock(nn.Module):
    """torchvision's BasicBlock under the small CNN's names (conv1, bn1, conv2, bn2, downsample)."""

    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class Stem(nn.Module):
    def __init__(self, c_out):
        super().__init__()
        self.conv = nn.Conv2d(3, c_out, 3, 2, 1, bias=False)
        self.bn = nn.BatchNorm2d(c_out)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class SmallCnn(nn.Module):
    """The small CNN: stages halve the resolution until the target stride, then keep it."""

    def __init__(self, channels, target_stride):
        super().__init__()
        self.stem = Stem(channels[0])
        stride, c_in, stages, self.strides = 2, channels[0], [], []
        for c in channels:
            s = 2 if stride < target_stride else 1
            stride *= s
            stages.append(nn.Sequential(BasicBlock(c_in, c, s), BasicBlock(c, c, 1)))
            self.strides.append(stride)
            c_in = c
        self.stages = nn.ModuleList(stages)
        self.channels = list(channels)

    def forward(self, x):
        """Every stage's output, first to last."""
        x, outs = self.stem(x), []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class BackboneBody(nn.Module):
    def __init__(self):
        super().__init__()
        self.body = SmallCnn(CHANNELS, SMALL_STRIDE)


class PositionEmbeddingSine(nn.Module):
    """Deformable DETR's sine embedding of a padding mask (B, H, W) -> (B, 2*npf, H, W)."""

    def __init__(self, num_pos_feats, temperature=10000, scale=2 * math.pi, centre_offset=0.5):
        super().__init__()
        self.npf, self.t, self.scale, self.offset = num_pos_feats, temperature, scale, centre_offset

    def forward(self, mask, dtype=torch.float64):
        not_mask = (~mask).to(dtype)
        y = not_mask.cumsum(1)
        x = not_mask.cumsum(2)
        eps = 1e-6
        y = (y - self.offset) / (y[:, -1:, :] + eps) * self.scale
        x = (x - self.offset) / (x[:, :, -1:] + eps) * self.scale
        dim_t = torch.arange(self.npf, dtype=dtype)
        dim_t = self.t ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / self.npf)
        px, py = x[..., None] / dim_t, y[..., None] / dim_t
        px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=4).flatten(3)
        py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=4).flatten(3)
        return torch.cat((py, px), dim=3).permute(0, 3, 1, 2)


class Joiner(nn.Sequential):
    """`backbone.0` (the CNN, `backbone.0.body.*`) and `backbone.1` (positions, no parameters)."""


# --- transformer -----------------------------------------------------------------------

class EncoderLayer(nn.Module):
    def __init__(self):
        super().__init__()
        self.self_attn = msda.MSDeformAttn(D, LEVELS, HEADS, ENC_POINTS)
        self.norm1 = nn.LayerNorm(D)
        self.linear1 = nn.Linear(D, FFN)
        self.linear2 = nn.Linear(FFN, D)
        self.norm2 = nn.LayerNorm(D)

    def forward(self, src, pos, ref, shapes, mask):
        src = self.norm1(src + self.self_attn(src + pos, ref, src, shapes, mask))
        return self.norm2(src + self.linear2(F.relu(self.linear1(src))))


class DecoderLayer(nn.Module):
    def __init__(self):
        super().__init__()
        self.cross_attn = msda.MSDeformAttn(D, LEVELS, HEADS, DEC_POINTS)
        self.norm1 = nn.LayerNorm(D)
        self.self_attn = nn.MultiheadAttention(D, HEADS, dropout=0.0)
        self.norm2 = nn.LayerNorm(D)
        self.linear1 = nn.Linear(D, FFN)
        self.linear2 = nn.Linear(FFN, D)
        self.norm3 = nn.LayerNorm(D)

    def forward(self, tgt, query_pos, ref, memory, shapes, mask):
        q = k = (tgt + query_pos).transpose(0, 1)
        tgt2 = self.self_attn(q, k, tgt.transpose(0, 1), need_weights=False)[0].transpose(0, 1)
        tgt = self.norm2(tgt + tgt2)
        tgt = self.norm1(tgt + self.cross_attn(tgt + query_pos, ref, memory, shapes, mask))
        return self.norm3(tgt + self.linear2(F.relu(self.linear1(tgt))))


class Stack(nn.Module):
    def __init__(self, make, n):
        super().__init__()
        self.layers = nn.ModuleList([make() for _ in range(n)])


def f32_constant(t):
    """A float32 constant of the reference, computed in float64 and rounded once."""
    return t.to(torch.float32).to(torch.float64)


def encoder_reference_points(shapes, valid_ratios):
    """`get_reference_points`: (B, S, L, 2) pixel centres, x first, scaled by the valid ratios."""
    refs = []
    for lvl, (h, w) in enumerate(shapes):
        ry, rx = torch.meshgrid(torch.linspace(0.5, h - 0.5, h), torch.linspace(0.5, w - 0.5, w), indexing="ij")
        ry = ry.reshape(-1)[None] / (valid_ratios[:, None, lvl, 1] * h)
        rx = rx.reshape(-1)[None] / (valid_ratios[:, None, lvl, 0] * w)
        refs.append(torch.stack((rx, ry), -1))
    ref = torch.cat(refs, 1)
    return ref[:, :, None] * valid_ratios[:, None]


def valid_ratio(mask):
    """(valid width / W, valid height / H) of one level's padding mask (B, H, W)."""
    _, h, w = mask.shape
    valid_h = (~mask[:, :, 0]).sum(1)
    valid_w = (~mask[:, 0, :]).sum(1)
    return torch.stack([valid_w.to(torch.float64) / w, valid_h.to(torch.float64) / h], -1)


class DeformableTransformer(nn.Module):
    def __init__(self):
        super().__init__()
        self.level_embed = nn.Parameter(torch.empty(LEVELS, D))
        self.encoder = Stack(EncoderLayer, ENC_LAYERS)
        self.decoder = Stack(DecoderLayer, DEC_LAYERS)
        self.reference_points = nn.Linear(D, 2)

    def forward(self, srcs, masks, pos_embeds, query_embed):
        flat, mask_flat, pos_flat, shapes = [], [], [], []
        for lvl, (src, mask, pos) in enumerate(zip(srcs, masks, pos_embeds)):
            b, c, h, w = src.shape
            shapes.append((h, w))
            flat.append(src.flatten(2).transpose(1, 2))
            mask_flat.append(mask.flatten(1))
            pos_flat.append(pos.flatten(2).transpose(1, 2) + self.level_embed[lvl].view(1, 1, -1))
        src, mask, pos = torch.cat(flat, 1), torch.cat(mask_flat, 1), torch.cat(pos_flat, 1)
        valid_ratios = torch.stack([valid_ratio(m) for m in masks], 1)  # (B, L, 2)

        ref = f32_constant(encoder_reference_points(shapes, valid_ratios))
        memory = src
        for layer in self.encoder.layers:
            memory = layer(memory, pos, ref, shapes, mask)

        query_pos, tgt = torch.split(query_embed, D, dim=1)
        query_pos = query_pos[None].expand(b, -1, -1)
        tgt = tgt[None].expand(b, -1, -1)
        reference = self.reference_points(query_pos).sigmoid()
        ref_input = reference[:, :, None] * valid_ratios[:, None]
        hs, out = [], tgt
        for layer in self.decoder.layers:
            out = layer(out, query_pos, ref_input, memory, shapes, mask)
            hs.append(out)
        return torch.stack(hs), reference, memory


class Mlp(nn.Module):
    def __init__(self, i, h, o, n):
        super().__init__()
        dims = [i] + [h] * (n - 1)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:] + [o]))

    def forward(self, x):
        for k, layer in enumerate(self.layers):
            x = layer(x) if k + 1 == len(self.layers) else F.relu(layer(x))
        return x


def inverse_sigmoid(x, eps=1e-5):
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class DeformableDETR(nn.Module):
    def __init__(self, num_logits):
        super().__init__()
        self.backbone = Joiner(BackboneBody(), PositionEmbeddingSine(D // 2))
        cnn = self.backbone[0].body
        read = cnn.channels[-3:]
        projs = [nn.Sequential(nn.Conv2d(c, D, 1), nn.GroupNorm(32, D)) for c in read]
        c_in = cnn.channels[-1]
        for _ in range(LEVELS - len(read)):
            projs.append(nn.Sequential(nn.Conv2d(c_in, D, 3, 2, 1), nn.GroupNorm(32, D)))
            c_in = D
        self.input_proj = nn.ModuleList(projs)
        self.transformer = DeformableTransformer()
        self.query_embed = nn.Embedding(QUERIES, 2 * D)
        class_embed, bbox_embed = nn.Linear(D, num_logits), Mlp(D, D, 4, 3)
        # Without box refinement the reference repeats one module per decoder layer.
        self.class_embed = nn.ModuleList([class_embed for _ in range(DEC_LAYERS)])
        self.bbox_embed = nn.ModuleList([bbox_embed for _ in range(DEC_LAYERS)])

    def forward(self, images):
        b, _, h, w = images.shape
        feats = self.backbone[0].body(images)[-3:]
        image_mask = torch.zeros(b, h, w, dtype=torch.bool)  # same-size images: no padding
        srcs, masks, pos = [], [], []

        def add(src):
            m = F.interpolate(image_mask[None].to(torch.float64), size=src.shape[-2:])[0].to(torch.bool)
            srcs.append(src)
            masks.append(m)
            pos.append(f32_constant(self.backbone[1](m)))

        for proj, feat in zip(self.input_proj, feats):
            add(proj(feat))
        for l in range(len(feats), LEVELS):
            add(self.input_proj[l](feats[-1] if l == len(feats) else srcs[-1]))
        hs, reference, memory = self.transformer(srcs, masks, pos, self.query_embed.weight)
        logits = torch.stack([self.class_embed[l](hs[l]) for l in range(len(hs))])
        boxes = []
        for l in range(len(hs)):
            tmp = self.bbox_embed[l](hs[l])
            tmp = torch.cat([tmp[..., :2] + inverse_sigmoid(reference), tmp[..., 2:]], -1)
            boxes.append(tmp.sigmoid())
        return {"logits": logits, "boxes": torch.stack(boxes), "hs": hs, "memory": memory}


class GraphDeformableDetr(nn.Module):
    """D3G's detectron2 wrapper: the detector under `detr.` (the graph head is not part of this)."""

    def __init__(self, num_logits):
        super().__init__()
        self.detr = DeformableDETR(num_logits)

    def forward(self, images):
        return self.detr(images)


# --- fixture -----------------------------------------------------------------------------

def save(path, tensors):
    """torch_reference_msda.save's hand-written safetensors, with F16 (which it does not list)."""
    kinds = {torch.float64: "F64", torch.float32: "F32", torch.float16: "F16", torch.int64: "I64", torch.uint8: "U8"}
    header, blobs, at = {}, [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous()
        raw = t.numpy().astype(t.numpy().dtype.newbyteorder("<")).tobytes()
        header[name] = {"dtype": kinds[t.dtype], "shape": list(t.shape), "data_offsets": [at, at + len(raw)]}
        blobs.append(raw)
        at += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))
    print(f"{path}: {os.path.getsize(path)} bytes")


def image_values(pixels):
    """The network input of u8 `pixels`: (u - 128) / 64, exact in every float type."""
    return (pixels.to(torch.float64) - 128) / 64


def f16_grid(t):
    return t.to(torch.float16).to(torch.float64)


def draw_parameters(model, g):
    """Every parameter and BN statistic at random, on the float16 grid."""
    norms = {f"{name}.weight" for name, m in model.named_modules()
             if isinstance(m, (nn.BatchNorm2d, nn.GroupNorm, nn.LayerNorm))}
    with torch.no_grad():
        for name, t in model.state_dict().items():
            leaf = name.rsplit(".", 1)[-1]
            if leaf == "num_batches_tracked":
                t.fill_(7)
                continue
            if leaf == "running_var":
                v = torch.rand(t.shape, generator=g) + 0.5
            elif leaf == "running_mean":
                v = torch.randn(t.shape, generator=g) * 0.2
            elif name in norms:
                v = 1 + torch.randn(t.shape, generator=g) * 0.2
            elif name.endswith("sampling_offsets.bias"):
                v = torch.randn(t.shape, generator=g) * 0.5  # pixels of each level
            elif name.endswith("sampling_offsets.weight"):
                v = torch.randn(t.shape, generator=g) * (0.5 / math.sqrt(D))
            elif t.dim() == 1:
                v = torch.randn(t.shape, generator=g) * 0.2
            elif name.endswith(("level_embed", "query_embed.weight")):
                v = torch.randn(t.shape, generator=g)
            else:  # linear and convolution weights, fan-in scaled (ReLU gain for convolutions)
                gain = 2.0 if t.dim() == 4 else 1.0
                v = torch.randn(t.shape, generator=g) * math.sqrt(gain / t[0].numel())
            t.copy_(f16_grid(v))


def sampling_stats(model, images):
    """How the MSDA samples of a forward fall: all four corners inside, some, none."""
    seen = [0, 0, 0]
    original = msda.core

    def counting(value, shapes, loc, attw):
        lv = torch.tensor([[w, h] for h, w in shapes], dtype=loc.dtype)
        xy = loc * lv[None, None, None, :, None, :] - 0.5
        x0, y0 = xy[..., 0].floor(), xy[..., 1].floor()
        w, h = lv[:, 0][None, None, None, :, None], lv[:, 1][None, None, None, :, None]
        inside = sum(((x0 + dx >= 0) & (x0 + dx < w) & (y0 + dy >= 0) & (y0 + dy < h)).to(torch.int64)
                     for dx in (0, 1) for dy in (0, 1))
        seen[0] += int((inside == 4).sum())
        seen[1] += int(((inside > 0) & (inside < 4)).sum())
        seen[2] += int((inside == 0).sum())
        return original(value, shapes, loc, attw)

    msda.core = counting
    try:
        model(images)
    finally:
        msda.core = original
    return seen


def float32_constants_error(shapes):
    """Max distance of the reference's float32 arithmetic from the once-rounded constants."""
    pe = PositionEmbeddingSine(D // 2)
    err = 0.0
    for h, w in shapes:
        m = torch.zeros(1, h, w, dtype=torch.bool)
        err = max(err, (pe(m, torch.float32).to(torch.float64) - f32_constant(pe(m))).abs().max().item())
    return err


def main():
    os.makedirs(OUT, exist_ok=True)
    g = torch.Generator().manual_seed(20240601)
    model = GraphDeformableDetr(CLASSES).eval()
    draw_parameters(model, g)
    pixels = torch.randint(0, 256, (BATCH, 3, IMAGE, IMAGE), generator=g, dtype=torch.uint8)
    images = image_values(pixels)
    # The softmax variant: the same model with a 99-logit class head of its own.
    softmax = GraphDeformableDetr(CLASSES + 1).eval()
    shared = {k: v for k, v in model.state_dict().items() if ".class_embed." not in k}
    missing = softmax.load_state_dict(shared, strict=False).missing_keys
    assert all(".class_embed." in k for k in missing), missing
    with torch.no_grad():
        head = softmax.detr.class_embed[0]
        head.weight.copy_(f16_grid(torch.randn(head.weight.shape, generator=g) / math.sqrt(D)))
        head.bias.copy_(f16_grid(torch.randn(head.bias.shape, generator=g) * 0.2))
        out, soft = model(images), softmax(images)
    assert torch.equal(soft["hs"], out["hs"]) and torch.equal(soft["boxes"], out["boxes"])

    shapes = [(8, 8), (4, 4), (2, 2), (1, 1)]
    assert out["memory"].shape[1] == sum(h * w for h, w in shapes)
    inside, some, none = sampling_stats(model, images)
    print(f"MSDA samples: {inside} with every corner inside, {some} across a border, {none} outside")
    assert inside and some and none
    print(f"reference float32 sine vs once-rounded: {float32_constants_error(shapes):.2e}")

    state = model.state_dict()
    assert any(k.startswith("detr.class_embed.1.") for k in state)
    weights = convert_state_dict(state, strip="detr.", float_dtype=torch.float16)
    assert not any(k.startswith(("class_embed.1.", "bbox_embed.1.", "detr.")) or "num_batches" in k
                   for k in weights)
    refined = dict(state)  # separate per-layer heads (box refinement) are refused, by name
    refined["detr.bbox_embed.1.layers.2.bias"] = state["detr.bbox_embed.1.layers.2.bias"] + 1
    try:
        convert_state_dict(refined, strip="detr.")
        raise AssertionError("a differing head copy was converted")
    except ConversionError as e:
        assert str(e).startswith("bbox_embed.1.layers.2.bias differs from bbox_embed.0.layers.2.bias"), e
    for k, v in weights.items():
        if v.is_floating_point():
            assert torch.equal(v.to(torch.float64), state["detr." + k]), k
    save(os.path.join(OUT, "detector_weights.safetensors"), weights)
    soft_weights = convert_state_dict(softmax.state_dict(), strip="detr.", float_dtype=torch.float16)
    save(os.path.join(OUT, "detector_softmax_head.safetensors"),
         {k: v for k, v in soft_weights.items() if k.startswith("class_embed.")})
    save(os.path.join(OUT, "detector_io.safetensors"), {
        "pixels": pixels,
        "logits": out["logits"], "softmax_logits": soft["logits"][-1], "boxes": out["boxes"],
        "hs": out["hs"], "memory": out["memory"],
    })


if __name__ == "__main__":
    main()
