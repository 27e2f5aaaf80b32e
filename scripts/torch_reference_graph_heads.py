#!/usr/bin/env python3
"""Writes fixtures/rcnn/graph_heads.safetensors: GVMRN's and GGNN's relation heads (`GraphHead`,
`GraphHeadGru` of the D3G code) and the relation cross-entropy (`RelCELoss`), in plain PyTorch,
f64, at small widths (baselines-spec §3, §4, §5).

PyG is not installed; its two layers are written out from their documented maths:

- GCNConv (`torch_geometric.nn.GCNConv`, defaults): x' = D^-1/2 (A + I) D^-1/2 X W^T + b. Every
  node gets one self-loop (existing ones are not doubled), D is the in-degree of the edge list
  with self-loops, edge (s -> t) carries the message norm * (X W^T)[s] into t.
- GatedGraphConv (`torch_geometric.nn.GatedGraphConv`, aggr "add"): per step m = h @ W[step],
  a_t = sum over edges (s -> t) of m_s, h = GRUCell(a, h). Here each image's pair nodes form a
  fully connected graph with self-loops (explicit edge list below).

Batch: 3 images with 3, 1 and 4 objects (the single object gives GVMRN one lone object node and
GGNN no node). Inputs: `objects` (8, C, 2, 2) and `unions` (9, C, 2, 2) (the triu pairs' union
maps, image after image). Parameters under `gvmrn.` and `ggnn.` + the reference's state-dict names (without
num_batches_tracked). Outputs (`out.gvmrn.{eval,train}.*`, `out.ggnn.{noprop,prop}.{eval,train}.*`) per head and mode: the logits (pairs in ordered order: triu
pairs, then reversed, image after image) and the gradients of sum(logits * R) w.r.t. both inputs,
R a fixed random (P, 3) tensor. "eval": random running statistics; "train": batch statistics
over all nodes of the batch. GGNN for use_propagation False (the released code: the GatedGraphConv
output is discarded) and True.

Relation loss: random logits (10, 3), labels, F.cross_entropy(weight=(0.1, 1, 1)), its gradient,
rel_acc and edge_recall as RelCELoss computes them.

    /work/torchenv/bin/python scripts/torch_reference_graph_heads.py [out_dir]   # default fixtures/rcnn
"""
import copy
import math
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_reference_msda import save  # noqa: E402

torch.set_default_dtype(torch.float64)
OUT = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "fixtures", "rcnn")
C, HID, CLS, STEPS, COUNTS, SP = 4, 6, 5, 3, (3, 1, 4), 2


def triu(n):
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


# ---------------------------------------------------------------- GCNConv (PyG maths)
class GCNConv(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.lin = nn.Linear(cin, cout, bias=False)
        self.bias = nn.Parameter(torch.zeros(cout))

    def forward(self, x, edges, n_nodes):
        kept = [(s, t) for s, t in edges if s != t]
        full = kept + [(i, i) for i in range(n_nodes)]
        src = torch.tensor([s for s, _ in full])
        dst = torch.tensor([t for _, t in full])
        deg = torch.zeros(n_nodes).index_add_(0, dst, torch.ones(len(full)))
        dinv = deg.pow(-0.5)
        norm = dinv[src] * dinv[dst]
        xw = self.lin(x)
        out = torch.zeros_like(xw).index_add_(0, dst, norm[:, None] * xw[src])
        return out + self.bias


class PygBatchNorm(nn.Module):  # torch_geometric.nn.norm.BatchNorm keeps a BatchNorm1d as `module`
    def __init__(self, n):
        super().__init__()
        self.module = nn.BatchNorm1d(n)

    def forward(self, x):
        return self.module(x)


class Block(nn.Module):  # PyG Sequential names its children module_0, module_1, ...
    def __init__(self, cin, cout):
        super().__init__()
        self.module_0 = GCNConv(cin, cout)
        self.module_1 = nn.ReLU()
        self.module_2 = PygBatchNorm(cout)

    def forward(self, x, edges, n):
        return self.module_2(self.module_1(self.module_0(x, edges, n)))


class Gvmrn(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv_obj = nn.ModuleList([Block(C, HID), GCNConv(HID, 3)])
        self.conv_rel = nn.ModuleList([Block(C, HID), GCNConv(HID, 3)])

    def forward(self, objects, unions):
        pooled_obj, pooled_uni = objects.mean((2, 3)), unions.mean((2, 3))
        feats, is_obj, edges, rel_nodes = [], [], [], []
        base, oo, uo = 0, 0, 0
        for n in COUNTS:
            pairs = triu(n)
            ordered = pairs + [(j, i) for i, j in pairs]
            for i in range(n):
                feats.append(pooled_obj[oo + i])
                is_obj.append(True)
                edges.append((base + i, base + i))
            for k, (s, d) in enumerate(ordered):
                r = base + n + k
                feats.append(pooled_uni[uo + k % len(pairs)])
                is_obj.append(False)
                edges += [(base + s, r), (r, base + d)]
                rel_nodes.append(r)
            base += n + len(ordered)
            oo += n
            uo += len(pairs)
        x = torch.stack(feats)
        mask = torch.tensor(is_obj)[:, None]
        for layer in range(2):
            obj = self.conv_obj[layer](x, edges, base)
            rel = self.conv_rel[layer](x, edges, base)
            x = torch.where(mask, obj, rel)
        return x[rel_nodes]


# ---------------------------------------------------------------- GGNN
class GatedGraphConv(nn.Module):
    def __init__(self, d, steps):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(steps, d, d))
        self.rnn = nn.GRUCell(d, d)

    def forward(self, h, edges):
        src = torch.tensor([s for s, _ in edges])
        dst = torch.tensor([t for _, t in edges])
        for step in range(self.weight.shape[0]):
            m = h @ self.weight[step]
            a = torch.zeros_like(m).index_add_(0, dst, m[src])
            h = self.rnn(a, h)
        return h


def position_code(d):
    code = torch.zeros(3, d)
    for p in range(3):
        for k in range(0, d, 2):
            angle = p / (10000.0 ** (k / d))
            code[p, k] = math.sin(angle)
            code[p, k + 1] = math.cos(angle)
    return code


class Ggnn(nn.Module):
    def __init__(self):
        super().__init__()
        # Indices 0-2 of the reference's init_proj hold the spatial mean, the position code
        # and the flattening, none with parameters.
        self.init_proj = nn.Sequential(nn.Identity(), nn.Identity(), nn.Identity(),
                                       nn.Linear(3 * C, HID), nn.ReLU(), nn.BatchNorm1d(HID))
        self.gru_layer = GatedGraphConv(HID, STEPS)
        self.cls_head = nn.Sequential(nn.Linear(HID, CLS), nn.ReLU(), nn.BatchNorm1d(CLS),
                                      nn.Linear(CLS, CLS), nn.ReLU(), nn.BatchNorm1d(CLS),
                                      nn.Linear(CLS, 3))

    def forward(self, objects, unions, use_propagation):
        pooled_obj, pooled_uni = objects.mean((2, 3)), unions.mean((2, 3))
        code = position_code(C)
        rows, edges = [], []
        base, oo, uo = 0, 0, 0
        for n in COUNTS:
            pairs = triu(n)
            ordered = pairs + [(j, i) for i, j in pairs]
            for k, (s, o) in enumerate(ordered):
                trio = torch.stack([pooled_obj[oo + s], pooled_obj[oo + o], pooled_uni[uo + k % len(pairs)]])
                rows.append((trio + code).reshape(-1))
            m = len(ordered)
            edges += [(base + a, base + b) for a in range(m) for b in range(m)]
            base += m
            oo += n
            uo += len(pairs)
        x = self.init_proj(torch.stack(rows))
        if use_propagation:
            x = self.gru_layer(x, edges)
        return self.cls_head(x)


def randomise(m, g):
    with torch.no_grad():
        for name, t in m.state_dict().items():
            if name.endswith("num_batches_tracked"):
                continue
            if name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            elif name.endswith("running_mean"):
                t.copy_(torch.randn(t.shape, generator=g) * 0.3)
            elif "module_2" in name or ("weight" in name and t.dim() == 1):  # BatchNorm affine
                t.copy_(torch.rand(t.shape, generator=g) + 0.5 if name.endswith("weight")
                        else torch.randn(t.shape, generator=g) * 0.3)
            elif name.startswith("cls_head") and name.endswith("bias"):
                # Positive biases keep the classifier's ReLUs open on the GRU's bounded state.
                t.copy_(torch.rand(t.shape, generator=g) * 0.5 + 0.3)
            else:
                scale = 0.3 if name.startswith("gru_layer") else 0.6
                t.copy_(torch.randn(t.shape, generator=g) * scale)


def run(model, objects, unions, r, train, **kw):
    m = copy.deepcopy(model)
    m.train(train)
    o = objects.clone().requires_grad_(True)
    u = unions.clone().requires_grad_(True)
    y = m(o, u, **kw)
    (y * r).sum().backward()
    return y.detach(), o.grad, u.grad


def main():
    g = torch.Generator().manual_seed(20240612)
    n_obj = sum(COUNTS)
    n_uni = sum(len(triu(n)) for n in COUNTS)
    n_pairs = 2 * n_uni
    objects = torch.randn(n_obj, C, SP, SP, generator=g)
    unions = torch.randn(n_uni, C, SP, SP, generator=g)
    r = torch.randn(n_pairs, 3, generator=g)
    t = {"inputs.objects": objects, "inputs.unions": unions, "inputs.r": r,
         "inputs.counts": torch.tensor(COUNTS, dtype=torch.int64)}

    gv = Gvmrn()
    randomise(gv, g)
    for k, v in gv.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            t["gvmrn." + k] = v
    for mode in ("eval", "train"):
        y, go, gu = run(gv, objects, unions, r, mode == "train")
        key = f"out.gvmrn.{mode}"
        assert (go.abs().sum((1, 2, 3)) > 0).sum() >= n_obj - 1 and (gu.abs().sum((1, 2, 3)) > 0).all(), key
        t[key + ".logits"], t[key + ".grad_objects"], t[key + ".grad_unions"] = y, go, gu

    gg = Ggnn()
    randomise(gg, g)
    for k, v in gg.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            t["ggnn." + k] = v
    for prop in (False, True):
        for mode in ("eval", "train"):
            y, go, gu = run(gg, objects, unions, r, mode == "train", use_propagation=prop)
            key = f"out.ggnn.{'prop' if prop else 'noprop'}.{mode}"
            # Every pair node must be live (the lone object of image 1 has no pair).
            assert (go.abs().sum((1, 2, 3)) > 0).sum() == n_obj - 1 and (gu.abs().sum((1, 2, 3)) > 0).all(), key
            t[key + ".logits"], t[key + ".grad_objects"], t[key + ".grad_unions"] = y, go, gu

    logits = (torch.randn(10, 3, generator=g) * 2).requires_grad_(True)
    labels = torch.tensor([0, 1, 2, 0, 0, 2, 1, 0, 1, 0])
    loss = F.cross_entropy(logits, labels, weight=torch.tensor([0.1, 1.0, 1.0]))
    loss.backward()
    hits = logits.detach().argmax(1) == labels
    t.update({"loss.logits": logits.detach(), "loss.labels": labels, "loss.value": loss.detach().reshape(1),
              "loss.grad": logits.grad, "loss.rel_acc": hits.double().mean().reshape(1),
              "loss.edge_recall": hits[labels > 0].double().mean().reshape(1)})

    os.makedirs(OUT, exist_ok=True)
    save(os.path.join(OUT, "graph_heads.safetensors"), t)


if __name__ == "__main__":
    main()
