#!/usr/bin/env python3
"""PyTorch cross-check of the `cpu_small` detector on a d3g manifest (a diagnostic tool).

Trains the same detector as the `cpu_small` preset — Small CNN 32/48/96/160 at stride 16
with batch norm, d=128, 2+2 post-norm layers, 20 two-stage queries (encoder proposals,
top-k by class score, detached reference boxes, content queries from the selected
tokens' features or learned, query position = MLP of the box sine embedding, per-layer
box refinement), Hungarian matching, CE (no-object 0.1) + 5·L1 + 2·GIoU on every
decoder layer and on the proposals, AdamW 5e-4 with 50 warmup steps then cosine to 5 %,
clipping at 0.1, flips and colour jitter — written independently in PyTorch, and writes
the final layer's predictions on the first 200 validation views as interchange JSONL, so
that the same data and metric compare both implementations:

    python scripts/torch_reference_detr.py MANIFEST_DIR STEPS OUT.jsonl
    d3g eval --input OUT.jsonl

MANIFEST_DIR holds `manifest.json` (e.g. `$D3G_CACHE/synth-v1/<params>/`). Every 150
steps it prints s/step as the mean since the start and the median of the last 150 steps.
Environment: TH (torch threads, 1), MEM (1: content queries from the memory, as `two_stage_memory`;
0: learned), LR (5e-4), COS (1: cosine; 0: constant after warmup), STRIDE (16 or 8),
O2M (0; k > 0 adds a one-to-many loss on every encoder token with each target repeated
k times), O2M_ONLY (1: with O2M, leave out the selected proposals' loss, as
`[loss.encoder] tokens = "all", repeats = k`; 0: keep both), STOP (stop after this many steps of the
STEPS-long schedule, as `d3g train --stop-after`), EVAL_AT (comma-separated steps at which
the predictions are also written, to OUT with `.step<N>` before its extension), SEED (0:
weights, data order and augmentation). Prints
class error and proposal CE every 150 steps. Not used by the tests;
needs torch, scipy, numpy and pillow. What it found is in docs/experiments/
(2026-12-12-rgb-run-convergence-and-head.md, 2026-12-24-token-grid.md).
"""
import json, math, sys, time, random, os
import numpy as np
import torch, torch.nn as nn, torch.nn.functional as F
from PIL import Image
from scipy.optimize import linear_sum_assignment

torch.set_num_threads(int(os.environ.get("TH", "1")))
SEED = int(os.environ.get("SEED", "0"))
torch.manual_seed(SEED); random.seed(SEED); np.random.seed(SEED)
D = sys.argv[1]; STEPS = int(sys.argv[2]); OUT = sys.argv[3]
MEMORY_CONTENT = os.environ.get("MEM", "1") == "1"
O2M = int(os.environ.get("O2M", "0")); O2M_ONLY = os.environ.get("O2M_ONLY", "0") == "1"
LR = float(os.environ.get("LR", "5e-4")); COS = os.environ.get("COS", "1") == "1"
STOP = int(os.environ.get("STOP", str(STEPS)))
EVAL_AT = {int(s) for s in os.environ.get("EVAL_AT", "").split(",") if s}
m = json.load(open(D + "/manifest.json"))
train = [r for r in m["records"] if r["split"] == "train"]
val = [r for r in m["records"] if r["split"] == "val"][:200]
MEAN = np.array([0.485, 0.456, 0.406], np.float32); STD = np.array([0.229, 0.224, 0.225], np.float32)
cache = {}
def load(r):
    if r["id"] not in cache:
        cache[r["id"]] = np.asarray(Image.open(D + "/" + r["rgb_path"]).convert("RGB"), np.float32) / 255.0
    return cache[r["id"]]
def sample(r, aug):
    im = load(r); b = np.array(r["boxes"], np.float32).reshape(-1, 4); S = im.shape[1]
    if aug and random.random() < 0.5:
        im = im[:, ::-1]; b = np.stack([S - b[:, 2], b[:, 1], S - b[:, 0], b[:, 3]], 1)
    if aug:
        f = [random.uniform(0.8, 1.2) for _ in range(3)]
        im = im * f[0]; g = (im @ np.array([0.299, 0.587, 0.114], np.float32)).mean()
        im = np.clip((im - g) * f[1] + g, 0, 1); gr = (im @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
        im = np.clip((im - gr) * f[2] + gr, 0, 1)
    x = ((im - MEAN) / STD).transpose(2, 0, 1).copy()
    cx = (b[:, 0] + b[:, 2]) / 2 / S; cy = (b[:, 1] + b[:, 3]) / 2 / S
    w = (b[:, 2] - b[:, 0]) / S; h = (b[:, 3] - b[:, 1]) / S
    return torch.from_numpy(x), {"labels": torch.tensor(r["labels"]), "boxes": torch.from_numpy(np.stack([cx, cy, w, h], 1))}

def conv_bn(ci, co, s):
    return nn.Sequential(nn.Conv2d(ci, co, 3, s, 1, bias=False), nn.BatchNorm2d(co))
class Basic(nn.Module):
    def __init__(s, ci, co, st):
        super().__init__(); s.c1 = conv_bn(ci, co, st); s.c2 = conv_bn(co, co, 1)
        s.down = nn.Sequential(nn.Conv2d(ci, co, 1, st, bias=False), nn.BatchNorm2d(co)) if (st != 1 or ci != co) else None
    def forward(s, x):
        y = s.c2(F.relu(s.c1(x))); return F.relu(y + (s.down(x) if s.down is not None else x))
class Small(nn.Module):
    def __init__(s, ch=(32, 48, 96, 160)):
        super().__init__(); s.stem = conv_bn(3, ch[0], 2); st = 2; ci = ch[0]; L = []
        for c in ch:
            k = 2 if st < int(os.environ.get('STRIDE','16')) else 1; st *= k; L += [Basic(ci, c, k), Basic(c, c, 1)]; ci = c
        s.body = nn.Sequential(*L)
        for mm in s.modules():
            if isinstance(mm, nn.Conv2d): nn.init.kaiming_normal_(mm.weight, mode="fan_out", nonlinearity="relu")
    def forward(s, x): return s.body(F.relu(s.stem(x)))

def sine_pe(h, w, d):
    npf = d // 2; y = torch.arange(1, h + 1).float()[:, None].expand(h, w) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1).float()[None, :].expand(h, w) / (w + 1e-6) * 2 * math.pi
    dim_t = 10000 ** (2 * (torch.arange(npf) // 2) / npf)
    px = x[..., None] / dim_t; py = y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), 3).flatten(2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), 3).flatten(2)
    return torch.cat((py, px), 2).reshape(h * w, d)[None]
def box_sine(b, npf):
    dim_t = 10000 ** (2 * (torch.arange(npf) // 2) / npf); outs = []
    for k in (1, 0, 2, 3):
        p = b[..., k, None] * 2 * math.pi / dim_t
        outs.append(torch.stack((p[..., 0::2].sin(), p[..., 1::2].cos()), -1).flatten(-2))
    return torch.cat(outs, -1)
class MLP(nn.Module):
    def __init__(s, i, h, o, n):
        super().__init__(); d = [i] + [h] * (n - 1); s.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(d, d[1:] + [o]))
    def forward(s, x):
        for k, l in enumerate(s.layers): x = F.relu(l(x)) if k < len(s.layers) - 1 else l(x)
        return x
class Enc(nn.Module):
    def __init__(s, d, nh, ff):
        super().__init__(); s.sa = nn.MultiheadAttention(d, nh, batch_first=True); s.l1 = nn.Linear(d, ff); s.l2 = nn.Linear(ff, d); s.n1 = nn.LayerNorm(d); s.n2 = nn.LayerNorm(d)
    def forward(s, x, pos):
        q = x + pos; x = s.n1(x + s.sa(q, q, x)[0]); return s.n2(x + s.l2(F.relu(s.l1(x))))
class Dec(nn.Module):
    def __init__(s, d, nh, ff):
        super().__init__(); s.sa = nn.MultiheadAttention(d, nh, batch_first=True); s.ca = nn.MultiheadAttention(d, nh, batch_first=True)
        s.l1 = nn.Linear(d, ff); s.l2 = nn.Linear(ff, d); s.n1 = nn.LayerNorm(d); s.n2 = nn.LayerNorm(d); s.n3 = nn.LayerNorm(d)
    def forward(s, t, mem, pos, qpos):
        q = t + qpos; t = s.n1(t + s.sa(q, q, t)[0]); t = s.n2(t + s.ca(t + qpos, mem + pos, mem)[0]); return s.n3(t + s.l2(F.relu(s.l1(t))))
def inv_sig(x, eps=1e-5):
    x = x.clamp(eps, 1 - eps); return torch.log(x / (1 - x))
class Model(nn.Module):
    def __init__(s, d=128, nh=8, ff=512, Q=20, C=98):
        super().__init__(); s.backbone = Small(); s.input_proj = nn.Conv2d(160, d, 1)
        s.enc = nn.ModuleList(Enc(d, nh, ff) for _ in range(2)); s.dec = nn.ModuleList(Dec(d, nh, ff) for _ in range(2)); s.dnorm = nn.LayerNorm(d)
        s.enc_output = nn.Linear(d, d); s.enc_norm = nn.LayerNorm(d); s.enc_cls = nn.Linear(d, C + 1); s.enc_box = MLP(d, d, 4, 3)
        s.class_embed = nn.Linear(d, C + 1); s.bbox_embed = MLP(d, d, 4, 3); s.ref_head = MLP(2 * d, d, d, 2)
        s.tgt = nn.Embedding(Q, d); s.Q = Q; s.C = C; s.d = d
        for n_, p in s.named_parameters():
            if (n_.startswith("enc.") or n_.startswith("dec.")) and p.dim() > 1: nn.init.xavier_uniform_(p)
    def forward(s, x):
        f = s.input_proj(s.backbone(x)); B, d, h, w = f.shape
        mem = f.flatten(2).transpose(1, 2); pos = sine_pe(h, w, d)
        for l in s.enc: mem = l(mem, pos)
        om = s.enc_norm(s.enc_output(mem)); el = s.enc_cls(om)
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        anc = inv_sig(torch.stack([(xs.flatten() + .5) / w, (ys.flatten() + .5) / h, torch.full((h * w,), .05), torch.full((h * w,), .05)], 1))[None]
        eu = s.enc_box(om) + anc
        sc = el.detach().softmax(-1)[..., :s.C].max(-1).values
        idx = sc.topk(s.Q, 1).indices
        g = lambda t: torch.gather(t, 1, idx[..., None].expand(-1, -1, t.shape[-1]))
        e_logits = g(el); e_boxes = g(eu).sigmoid(); ref = e_boxes.detach()
        t = g(om).detach() if MEMORY_CONTENT else s.tgt.weight[None].expand(B, -1, -1)
        outs = []
        for l in s.dec:
            qpos = s.ref_head(box_sine(ref, d // 2)); t = l(t, mem, pos, qpos); hn = s.dnorm(t)
            bx = (s.bbox_embed(hn) + inv_sig(ref)).sigmoid(); ref = bx.detach(); outs.append((s.class_embed(hn), bx))
        return outs, (e_logits, e_boxes), (el, eu.sigmoid())

def xyxy(b): return torch.stack([b[..., 0] - b[..., 2] / 2, b[..., 1] - b[..., 3] / 2, b[..., 0] + b[..., 2] / 2, b[..., 1] + b[..., 3] / 2], -1)
def giou(a, b):
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])
    lt = torch.max(a[:, None, :2], b[None, :, :2]); rb = torch.min(a[:, None, 2:], b[None, :, 2:]); wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]; union = area(a)[:, None] + area(b)[None] - inter; iou = inter / union
    lt = torch.min(a[:, None, :2], b[None, :, :2]); rb = torch.max(a[:, None, 2:], b[None, :, 2:]); wh = (rb - lt).clamp(min=0)
    enc = wh[..., 0] * wh[..., 1]; return iou - (enc - union) / enc
@torch.no_grad()
def match(logits, boxes, tg):
    out = []
    for b in range(logits.shape[0]):
        t = tg[b]; p = logits[b].softmax(-1)
        c = -p[:, t["labels"]] + 5 * torch.cdist(boxes[b], t["boxes"], p=1) - 2 * giou(xyxy(boxes[b]), xyxy(t["boxes"]))
        i, j = linear_sum_assignment(c.numpy()); out.append((torch.as_tensor(i), torch.as_tensor(j)))
    return out
def losses(logits, boxes, tg, nb, C):
    ind = match(logits, boxes, tg); B, Q, _ = logits.shape
    tc = torch.full((B, Q), C, dtype=torch.long)
    for b, (i, j) in enumerate(ind): tc[b, i] = tg[b]["labels"][j]
    wt = torch.ones(C + 1); wt[C] = 0.1
    ce = F.cross_entropy(logits.transpose(1, 2), tc, wt)
    sb = torch.cat([boxes[b, i] for b, (i, _) in enumerate(ind)]); tb = torch.cat([tg[b]["boxes"][j] for b, (_, j) in enumerate(ind)])
    l1 = F.l1_loss(sb, tb, reduction="sum") / nb; gi = (1 - torch.diag(giou(xyxy(sb), xyxy(tb)))).sum() / nb
    ml = torch.cat([logits[b, i] for b, (i, _) in enumerate(ind)]); tl = torch.cat([tg[b]["labels"][j] for b, (_, j) in enumerate(ind)])
    err = 100 - (ml.argmax(-1) == tl).float().mean().item() * 100
    return ce + 5 * l1 + 2 * gi, err, ce.item()

def write_predictions(path):
    model.eval()
    with open(path, "w") as f, torch.no_grad():
        for r in val:
            x, t = sample(r, False); outs, _, _ = model(x[None]); lg, bx = outs[-1]
            p = lg[0].softmax(-1)[:, :C]; sc, lab = p.max(-1); S = r["width"]
            bb = (xyxy(bx[0]) * S).tolist()
            f.write(json.dumps({"image_id": r["id"], "subset": r["level"], "gt": {"boxes": r["boxes"], "labels": r["labels"], "graph": r["graph"]},
                                "pred": {"boxes": bb, "labels": lab.tolist(), "scores": sc.tolist(), "graph": [[0.0] * len(bb) for _ in bb]}}) + "\n")
    model.train()
model = Model(); C = 98
opt = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=1e-4)
def lr_at(s):
    if s < 50: return (s + 1) / 50
    if not COS: return 1.0
    p = (s - 50) / max(1, STEPS - 50); return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * p))
perm = []; t0 = time.time(); log = []; step_s = []
for step in range(STOP):
    ts = time.perf_counter()
    if len(perm) < 8: perm += random.sample(range(len(train)), len(train))
    bi = [perm.pop() for _ in range(8)]; xs, tg = zip(*[sample(train[i], True) for i in bi])
    x = torch.stack(xs); nb = max(1, sum(len(t["labels"]) for t in tg))
    for gparam in opt.param_groups: gparam["lr"] = LR * lr_at(step)
    model.train(); outs, (el, eb), (dl, db) = model(x)
    tot = 0
    for lg, bx in outs: l, err, ce = losses(lg, bx, tg, nb, C); tot = tot + l
    le, _, cee = losses(el, eb, tg, nb, C)
    if not (O2M > 0 and O2M_ONLY): tot = tot + le
    if O2M > 0:
        rep = [{"labels": t["labels"].repeat(O2M), "boxes": t["boxes"].repeat(O2M, 1)} for t in tg]
        ld, _, _ = losses(dl, db, rep, nb * O2M, C); tot = tot + ld
    opt.zero_grad(); tot.backward(); torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1); opt.step()
    log.append((err, cee)); step_s.append(time.perf_counter() - ts)
    if step + 1 in EVAL_AT:
        base, ext = os.path.splitext(OUT); write_predictions(f"{base}.step{step + 1}{ext}")
    if (step + 1) % 150 == 0:
        a = np.array(log[-150:]); med = float(np.median(step_s[-150:]))
        print(f"step {step+1} cls_err {a[:,0].mean():.2f} ce_enc {a[:,1].mean():.2f} s/step {(time.time()-t0)/(step+1):.2f} (median of the last 150: {med:.4f})", flush=True)
write_predictions(OUT)
print("done", time.time() - t0)
