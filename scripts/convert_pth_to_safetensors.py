#!/usr/bin/env python3
"""Convert a PyTorch DETR / Deformable DETR / D3G checkpoint (.pth) to safetensors for `d3g-model`.

Our parameter names are facebookresearch/detr's and fundamentalvision/Deformable-DETR's
state-dict keys (and paolotron/D3G's `graph_embed.*`), so no renaming is needed: this
script unwraps the checkpoint, optionally strips a prefix, drops BN `num_batches_tracked`
counters and, for a Deformable DETR, the repeated heads (below), then writes the tensors.

Deformable DETR without box refinement shares one class head and one box head between all
decoder layers, and its state dict repeats them as `class_embed.{0..L-1}.*` and
`bbox_embed.{0..L-1}.*`. Our model holds index 0 only: every `class_embed.{i}` /
`bbox_embed.{i}` with i >= 1 is checked to equal index 0 and dropped. A copy that differs
(a checkpoint trained with box refinement, where the heads are separate modules, which
this model does not support) is an error naming the key.

Usage:
    python scripts/convert_pth_to_safetensors.py detr-r50-e632da11.pth detr-r50.safetensors
    # then, in Rust:
    #   d3g_model::weights::load_into(&varmap, path, &LoadOptions::detector_from_coco())
    # which loads the detector, keeps `graph_embed.*` freshly initialised and
    # re-initialises `class_embed` (COCO: 92 outputs, MetaGraspNetV2: 99).
    python scripts/convert_pth_to_safetensors.py --strip detr. d3g_deformable.pth d3g-deformable.safetensors

Requirements: torch and safetensors (`pip install torch safetensors`) for the command line;
`convert_state_dict` needs torch only (scripts/torch_reference_deformable.py writes its
fixture through it with its own writer).

Options:
    --key KEY      entry holding the state dict (default "model", DETR's layout; use ""
                   when the file is a bare state dict)
    --strip PREFIX remove this prefix from every key (e.g. "detr." for D3G's detectron2
                   wrappers `GraphDetr` / `GraphDeformableDetr`, whose detector lives under
                   `self.detr`)
"""

import argparse
import re
import sys

# `class_embed.3.weight`, `bbox_embed.1.layers.0.bias`: a per-layer copy of a shared head.
REPEATED_HEAD = re.compile(r"^(class_embed|bbox_embed)\.(\d+)\.(.+)$")


class ConversionError(ValueError):
    """A state dict that cannot be converted (the message names the key)."""


def convert_state_dict(state, strip="", float_dtype=None):
    """Our safetensors layout of a PyTorch state dict: `{name: contiguous tensor}`.

    - keys starting with `strip` lose it (keys without it are kept as they are);
    - `num_batches_tracked` counters and non-tensor entries are dropped;
    - `class_embed.{i}.*` / `bbox_embed.{i}.*` for i >= 1 are dropped once checked equal
      to index 0 (a missing index 0 or a differing copy raises `ConversionError`);
    - floating tensors are cast to `float_dtype` (default float32), others kept.
    """
    import torch

    float_dtype = torch.float32 if float_dtype is None else float_dtype
    named = {}
    for name, tensor in state.items():
        if not torch.is_tensor(tensor) or name.endswith("num_batches_tracked"):
            continue  # FrozenBatchNorm2d has no counter; trainable BN counters are not weights
        if strip and name.startswith(strip):
            name = name[len(strip):]
        if name in named:
            raise ConversionError(f"{name}: two entries map to this key after stripping {strip!r}")
        named[name] = tensor
    out = {}
    for name, tensor in named.items():
        head = REPEATED_HEAD.match(name)
        if head and head.group(2) != "0":
            kind, index, rest = head.groups()
            first = f"{kind}.0.{rest}"
            if first not in named:
                raise ConversionError(f"{name}: a per-layer head copy without {first}")
            if named[first].shape != tensor.shape or not torch.equal(named[first], tensor):
                raise ConversionError(
                    f"{name} differs from {first}: the decoder layers have separate heads "
                    "(box refinement), which this model does not support"
                )
            continue
        tensor = tensor.detach().contiguous()
        out[name] = tensor.to(float_dtype) if tensor.is_floating_point() else tensor
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("input", help="checkpoint .pth")
    parser.add_argument("output", help="output .safetensors")
    parser.add_argument("--key", default="model", help='state-dict entry ("" for none)')
    parser.add_argument("--strip", default="", help="key prefix to remove")
    args = parser.parse_args()

    import torch
    from safetensors.torch import save_file

    ckpt = torch.load(args.input, map_location="cpu", weights_only=False)
    state = ckpt[args.key] if args.key else ckpt
    if not isinstance(state, dict):
        print(f"{args.input}: entry {args.key!r} is not a state dict", file=sys.stderr)
        return 1
    try:
        out = convert_state_dict(state, strip=args.strip)
    except ConversionError as e:
        print(f"{args.input}: {e}", file=sys.stderr)
        return 1
    save_file(out, args.output)
    print(f"wrote {len(out)} tensors to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
