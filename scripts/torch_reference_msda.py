#!/usr/bin/env python3
"""Writes the multi-scale deformable attention fixtures of fixtures/deformable/ (f64, PyTorch).

The reference is written from the maths of Deformable DETR (fundamentalvision/Deformable-DETR,
`models/ops/functions/ms_deform_attn_func.py::ms_deform_attn_core_pytorch` and
`models/ops/modules/ms_deform_attn.py::MSDeformAttn`):

- core: per level, value (B, H_l*W_l, M, Dh) -> (B*M, Dh, H_l, W_l); grid = 2*loc - 1;
  F.grid_sample(bilinear, padding zeros, align_corners=False) -> (B*M, Dh, Lq, P); the samples
  of all levels and points weighted by the attention weights and summed -> (B, Lq, M*Dh).
- layer: value = value_proj(input), rows where the padding mask is True set to 0;
  offsets = sampling_offsets(query) viewed (B, Lq, M, L, P, 2); weights = softmax over L*P of
  attention_weights(query) per head; loc = ref[:, :, None, :, None, :] + offsets / (W_l, H_l);
  output_proj(core(...)).

The core output is checked here against a direct four-corner loop (the closed form of
crates/d3g-model/src/deformable/msda.rs) before anything is written.

Files (safetensors, written by hand: 8-byte little-endian header length, JSON header, data):
- core.safetensors: levels (L, 2) i64 (H, W); value, loc, attw; upstream gradient `grad_out`;
  `out` and `grad_value`, `grad_loc`, `grad_attw` of sum(out * grad_out).
- module.safetensors: the layer's parameters under their state-dict names; `query`,
  `reference_points`, `input`, `padding_mask` (u8, 1 = padding), `levels`, `grad_out`;
  `out`; `grad_query`, `grad_reference_points`, `grad_input` and `grad.<parameter>`;
  `grid_init_bias` (f32, the reference's `_reset_parameters` grid for M=8, L=4, P=4).

    /work/torchenv/bin/python scripts/torch_reference_msda.py [out_dir]   # default fixtures/deformable
"""
import json, math, os, struct, sys

import torch
import torch.nn.functional as F

torch.set_default_dtype(torch.float64)
OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "deformable")
LEVELS = [(6, 7), (3, 4), (2, 2), (1, 1)]  # (H, W), odd shapes on purpose


def core(value, shapes, loc, attw):
    """ms_deform_attn_core_pytorch, from the maths."""
    b, _, m, dh = value.shape
    _, lq, _, l, p, _ = loc.shape
    per_level = value.split([h * w for h, w in shapes], dim=1)
    grid = 2 * loc - 1
    samples = []
    for i, (h, w) in enumerate(shapes):
        v = per_level[i].flatten(2).transpose(1, 2).reshape(b * m, dh, h, w)
        g = grid[:, :, :, i].transpose(1, 2).flatten(0, 1)  # (B*M, Lq, P, 2)
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    a = attw.transpose(1, 2).reshape(b * m, 1, lq, l * p)
    out = (torch.stack(samples, dim=-2).flatten(-2) * a).sum(-1)  # (B*M, Dh, Lq)
    return out.view(b, m * dh, lq).transpose(1, 2).contiguous()


def core_loop(value, shapes, loc, attw):
    """The four-corner closed form, one sample at a time (a check of `core`)."""
    b, _, m, dh = value.shape
    _, lq, _, l, p, _ = loc.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(b, lq, m, dh)
    for bi in range(b):
        for q in range(lq):
            for mi in range(m):
                for li, (h, w) in enumerate(shapes):
                    for pi in range(p):
                        x = loc[bi, q, mi, li, pi, 0].item() * w - 0.5
                        y = loc[bi, q, mi, li, pi, 1].item() * h - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        fx, fy = x - x0, y - y0
                        for dy in (0, 1):
                            for dx in (0, 1):
                                cx, cy = x0 + dx, y0 + dy
                                if 0 <= cx < w and 0 <= cy < h:
                                    wgt = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
                                    row = starts[li] + cy * w + cx
                                    out[bi, q, mi] += attw[bi, q, mi, li, pi] * wgt * value[bi, row, mi]
    return out.reshape(b, lq, m * dh)


class MSDeformAttn(torch.nn.Module):
    def __init__(self, d_model, n_levels, n_heads, n_points):
        super().__init__()
        self.d, self.l, self.m, self.p = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = torch.nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = torch.nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = torch.nn.Linear(d_model, d_model)
        self.output_proj = torch.nn.Linear(d_model, d_model)

    def forward(self, query, ref, inp, shapes, padding_mask):
        b, lq, _ = query.shape
        s = inp.shape[1]
        value = self.value_proj(inp).masked_fill(padding_mask[..., None], 0.0)
        value = value.view(b, s, self.m, self.d // self.m)
        off = self.sampling_offsets(query).view(b, lq, self.m, self.l, self.p, 2)
        aw = self.attention_weights(query).view(b, lq, self.m, self.l * self.p)
        aw = F.softmax(aw, -1).view(b, lq, self.m, self.l, self.p)
        normaliser = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype)  # x first
        loc = ref[:, :, None, :, None, :] + off / normaliser[None, None, None, :, None, :]
        return self.output_proj(core(value, shapes, loc, aw))


def grid_init(n_heads, n_levels, n_points):
    """`_reset_parameters`' sampling_offsets.bias, in float32 as the reference computes it."""
    thetas = torch.arange(n_heads, dtype=torch.float32) * (2.0 * math.pi / n_heads)
    grid = torch.stack([thetas.cos(), thetas.sin()], -1)
    grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(n_heads, 1, 1, 2).repeat(1, n_levels, n_points, 1)
    for i in range(n_points):
        grid[:, :, i, :] *= i + 1
    return grid.reshape(-1)


def save(path, tensors):
    kinds = {torch.float64: "F64", torch.float32: "F32", torch.int64: "I64", torch.uint8: "U8"}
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


def core_fixture():
    g = torch.Generator().manual_seed(20240501)
    b, m, dh, p, lq = 2, 2, 4, 3, 5
    s, l = sum(h * w for h, w in LEVELS), len(LEVELS)
    value = torch.randn(b, s, m, dh, generator=g).requires_grad_()
    loc = (torch.rand(b, lq, m, l, p, 2, generator=g) * 1.4 - 0.2).requires_grad_()  # [-0.2, 1.2]
    attw = torch.rand(b, lq, m, l, p, generator=g).requires_grad_()
    grad_out = torch.randn(b, lq, m * dh, generator=g)
    out = core(value, LEVELS, loc, attw)
    err = (out - core_loop(value, LEVELS, loc, attw)).abs().max().item()
    assert err < 1e-13, f"grid_sample core and the corner loop differ by {err}"
    gv, gl, ga = torch.autograd.grad((out * grad_out).sum(), [value, loc, attw])
    save(os.path.join(OUT, "core.safetensors"), {
        "levels": torch.tensor(LEVELS, dtype=torch.int64), "value": value, "loc": loc, "attw": attw,
        "grad_out": grad_out, "out": out, "grad_value": gv, "grad_loc": gl, "grad_attw": ga,
    })


def module_fixture():
    g = torch.Generator().manual_seed(20240502)
    d, l, m, p, b, lq = 8, len(LEVELS), 2, 3, 2, 5
    s = sum(h * w for h, w in LEVELS)
    layer = MSDeformAttn(d, l, m, p)
    with torch.no_grad():
        for name, t in layer.named_parameters():
            # Offsets of a few pixels (samples leave their level), peaked softmax logits.
            t.copy_(torch.randn(t.shape, generator=g) * (0.5 if "weight" in name else 0.3))
    query = torch.randn(b, lq, d, generator=g).requires_grad_()
    ref = torch.rand(b, lq, l, 2, generator=g).requires_grad_()
    inp = torch.randn(b, s, d, generator=g).requires_grad_()
    # Image 0 is padded: per level its last column (and on the finest level its last row too).
    mask = torch.zeros(b, s, dtype=torch.bool)
    start = 0
    for i, (h, w) in enumerate(LEVELS):
        lvl = torch.zeros(h, w, dtype=torch.bool)
        if w > 1:
            lvl[:, -1] = True
        if i == 0:
            lvl[-1, :] = True
        mask[0, start:start + h * w] = lvl.flatten()
        start += h * w
    grad_out = torch.randn(b, lq, d, generator=g)
    out = layer(query, ref, inp, LEVELS, mask)
    params = dict(layer.named_parameters())
    grads = torch.autograd.grad((out * grad_out).sum(), [query, ref, inp] + list(params.values()))
    tensors = {name: t for name, t in params.items()}
    tensors.update({f"grad.{name}": gr for name, gr in zip(params, grads[3:])})
    tensors.update({
        "levels": torch.tensor(LEVELS, dtype=torch.int64), "query": query, "reference_points": ref,
        "input": inp, "padding_mask": mask.to(torch.uint8), "grad_out": grad_out, "out": out,
        "grad_query": grads[0], "grad_reference_points": grads[1], "grad_input": grads[2],
        "grid_init_bias": grid_init(8, 4, 4),
    })
    save(os.path.join(OUT, "module.safetensors"), tensors)


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    core_fixture()
    module_fixture()
