#!/usr/bin/env python3
"""Convert a PyTorch DETR / D3G checkpoint (.pth) to safetensors for `d3g-model`.

Our parameter names are facebookresearch/detr's state-dict keys (and paolotron/D3G's
`graph_embed.*`), so no renaming is needed: this script only unwraps the checkpoint and
writes the tensors. Never needed by the tests (they generate their fixtures in Rust).

Usage:
    python scripts/convert_pth_to_safetensors.py detr-r50-e632da11.pth detr-r50.safetensors
    # then, in Rust:
    #   d3g_model::weights::load_into(&varmap, path, &LoadOptions::detector_from_coco())
    # which loads the detector, keeps `graph_embed.*` freshly initialised and
    # re-initialises `class_embed` (COCO: 92 outputs, MetaGraspNetV2: 99).

Requirements: torch and safetensors (`pip install torch safetensors`).

Options:
    --key KEY      entry holding the state dict (default "model", DETR's layout; use ""
                   when the file is a bare state dict)
    --strip PREFIX remove this prefix from every key (e.g. "detr." for D3G's detectron2
                   wrapper `GraphDetr`, whose DETR lives under `self.detr`)
"""

import argparse
import sys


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
    out = {}
    for name, tensor in state.items():
        if not torch.is_tensor(tensor):
            continue
        if name.endswith("num_batches_tracked"):
            continue  # FrozenBatchNorm2d has none; trainable BN counters are not weights
        if args.strip and name.startswith(args.strip):
            name = name[len(args.strip):]
        out[name] = tensor.detach().contiguous().float() if tensor.is_floating_point() else tensor.contiguous()
    save_file(out, args.output)
    print(f"wrote {len(out)} tensors to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
