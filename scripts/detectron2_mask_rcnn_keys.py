#!/usr/bin/env python3
"""The state-dict keys and shapes of detectron2's Mask R-CNN with a ResNet + FPN backbone
(`build_resnet_fpn_backbone`, `StandardRPNHead`, `StandardROIHeads` with
`FastRCNNConvFCHead`, `FastRCNNOutputLayers` and `MaskRCNNConvUpsampleHead`), written out
from detectron2's module definitions, for a given set of widths.

    python scripts/detectron2_mask_rcnn_keys.py keys CONFIG.json OUT.json
        writes {key: shape} (the fixture fixtures/rcnn/mask_rcnn_R_50_FPN_keys.json is
        `keys` of the R50-FPN config below)
    python scripts/detectron2_mask_rcnn_keys.py pkl CONFIG.json OUT.pkl SEED
        writes a model-zoo style pickle ({"model": {key: float32 array}, "__author__": ...})
        with seeded random values, plus pixel_mean / pixel_std, for the converter test

CONFIG.json holds: input_channels, stem_channels, blocks [4], bottleneck_channels [4],
out_channels [4], fpn_channels, anchors_per_location, fc_dim, num_classes, mask_conv_dim,
mask_num_conv, pooler_resolution (box head, 7). A config of "r50" gives detectron2's
mask_rcnn_R_50_FPN_1x with D3G's 97 classes. Needs numpy only for `pkl`.
"""
import json, pickle, sys

R50 = {
    "input_channels": 3, "stem_channels": 64, "blocks": [3, 4, 6, 3],
    "bottleneck_channels": [64, 128, 256, 512], "out_channels": [256, 512, 1024, 2048],
    "fpn_channels": 256, "anchors_per_location": 3, "fc_dim": 1024, "num_classes": 97,
    "mask_conv_dim": 256, "mask_num_conv": 4, "pooler_resolution": 7,
}


def keys(c):
    out = {}

    def conv_norm(prefix, cout, cin, k):
        # detectron2's Conv2d with a norm: weight, no bias, the norm's four tensors.
        out[prefix + ".weight"] = [cout, cin, k, k]
        for t in ["weight", "bias", "running_mean", "running_var"]:
            out[prefix + ".norm." + t] = [cout]

    bu = "backbone.bottom_up."
    conv_norm(bu + "stem.conv1", c["stem_channels"], c["input_channels"], 7)
    cin = c["stem_channels"]
    for s in range(4):
        width, cout = c["bottleneck_channels"][s], c["out_channels"][s]
        for k in range(c["blocks"][s]):
            p = f"{bu}res{s + 2}.{k}."
            if k == 0 and cin != cout:
                conv_norm(p + "shortcut", cout, cin, 1)
            conv_norm(p + "conv1", width, cin, 1)
            conv_norm(p + "conv2", width, width, 3)
            conv_norm(p + "conv3", cout, width, 1)
            cin = cout
    f = c["fpn_channels"]
    for s in range(4):
        # FPN convs have biases (norm "").
        out[f"backbone.fpn_lateral{s + 2}.weight"] = [f, c["out_channels"][s], 1, 1]
        out[f"backbone.fpn_lateral{s + 2}.bias"] = [f]
        out[f"backbone.fpn_output{s + 2}.weight"] = [f, f, 3, 3]
        out[f"backbone.fpn_output{s + 2}.bias"] = [f]
    a = c["anchors_per_location"]
    rpn = "proposal_generator.rpn_head."
    out[rpn + "conv.weight"], out[rpn + "conv.bias"] = [f, f, 3, 3], [f]
    out[rpn + "objectness_logits.weight"], out[rpn + "objectness_logits.bias"] = [a, f, 1, 1], [a]
    out[rpn + "anchor_deltas.weight"], out[rpn + "anchor_deltas.bias"] = [4 * a, f, 1, 1], [4 * a]
    r, fc, k = c["pooler_resolution"], c["fc_dim"], c["num_classes"]
    out["roi_heads.box_head.fc1.weight"], out["roi_heads.box_head.fc1.bias"] = [fc, f * r * r], [fc]
    out["roi_heads.box_head.fc2.weight"], out["roi_heads.box_head.fc2.bias"] = [fc, fc], [fc]
    out["roi_heads.box_predictor.cls_score.weight"] = [k + 1, fc]
    out["roi_heads.box_predictor.cls_score.bias"] = [k + 1]
    out["roi_heads.box_predictor.bbox_pred.weight"] = [4 * k, fc]
    out["roi_heads.box_predictor.bbox_pred.bias"] = [4 * k]
    m, cin = c["mask_conv_dim"], f
    for i in range(c["mask_num_conv"]):
        out[f"roi_heads.mask_head.mask_fcn{i + 1}.weight"] = [m, cin, 3, 3]
        out[f"roi_heads.mask_head.mask_fcn{i + 1}.bias"] = [m]
        cin = m
    # ConvTranspose2d weights are (in, out, k, k).
    out["roi_heads.mask_head.deconv.weight"] = [cin, m, 2, 2]
    out["roi_heads.mask_head.deconv.bias"] = [m]
    out["roi_heads.mask_head.predictor.weight"] = [k, m, 1, 1]
    out["roi_heads.mask_head.predictor.bias"] = [k]
    return out


def main():
    mode, cfg_path, out_path = sys.argv[1:4]
    c = R50 if cfg_path == "r50" else json.load(open(cfg_path))
    shapes = keys(c)
    if mode == "keys":
        with open(out_path, "w") as f:
            json.dump(shapes, f, indent=0, sort_keys=True)
            f.write("\n")
    elif mode == "pkl":
        import numpy as np
        rng = np.random.default_rng(int(sys.argv[4]))
        model = {k: rng.standard_normal(s).astype(np.float32) * 0.1 for k, s in shapes.items()}
        for k in model:
            if k.endswith("running_var"):
                model[k] = np.abs(model[k]) + 0.5
        model["pixel_mean"] = np.array([[[103.53]], [[116.28]], [[123.675]]], dtype=np.float32)
        model["pixel_std"] = np.ones((3, 1, 1), dtype=np.float32)
        with open(out_path, "wb") as f:
            pickle.dump({"model": model, "__author__": "Detectron2 Model Zoo"}, f)
    else:
        sys.exit(f"unknown mode {mode!r} (keys or pkl)")


if __name__ == "__main__":
    main()
