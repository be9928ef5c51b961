#!/usr/bin/env python3
"""An independent NumPy EfficientNet-Lite0 (stride-16 tokens), for two uses:

    efficientnet_reference.py tokens WEIGHTS IN.npy OUT.npy
        RGB [B, 3, H, W] in [0, 1] -> tokens [B, (H/16)(W/16), 112]: the reference values that
        policies/tests/efficientnet.rs checks the candle encoder against. Written from the
        architecture (EfficientNet-B0's stage table, no squeeze-excitation, ReLU6, BatchNorm
        eps 1e-3 applied unfolded, TensorFlow SAME padding by explicit im2col), not from the
        Rust code.
    efficientnet_reference.py grasp WEIGHTS DEMOS_DIR
        first_frame_grasp.py's cross-validated linear read-out of pick_cup's grasp point, on
        each camera's first-frame tokens of the pretrained trunk at the end of each of its
        stride-8, -16 and -16 (112-wide) stages.

WEIGHTS: the safetensors file `just setup` converts (third_party/efficientnet/).
"""

import sys

import numpy as np

from first_frame_side import read_safetensors

STAGES = [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80), (3, 5, 1, 6, 112)]
MEAN = np.array([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1)
STD = np.array([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1)


def conv(x, w, stride, depthwise=False):
    """TensorFlow SAME convolution by im2col: x [N, C, H, W], w [O, C or 1, k, k]."""
    _, _, h, wd = x.shape
    k = w.shape[-1]
    oh, ow = -(-h // stride), -(-wd // stride)
    ph, pw = max((oh - 1) * stride + k - h, 0), max((ow - 1) * stride + k - wd, 0)
    x = np.pad(x, ((0, 0), (0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2)))
    cols = np.stack([x[:, :, i:i + stride * oh:stride, j:j + stride * ow:stride] for i in range(k) for j in range(k)], 2)
    if depthwise:
        return np.einsum("nckhw,ck->nchw", cols, w.reshape(w.shape[0], k * k))
    return np.einsum("nckhw,ock->nohw", cols, w.reshape(w.shape[0], w.shape[1], k * k), optimize=True)


def batch_norm(x, weights, prefix):
    g, b, m, v = (weights[f"{prefix}.{s}"] for s in ("weight", "bias", "running_mean", "running_var"))
    return (x - m[None, :, None, None]) / np.sqrt(v + 1e-3)[None, :, None, None] * g[None, :, None, None] + b[None, :, None, None]


def relu6(x):
    return np.clip(x, 0.0, 6.0)


def stage_maps(weights, pixels):
    """The feature map at the end of every stage, [N, C, h, w] each."""
    x = relu6(batch_norm(conv((pixels - MEAN) / STD, weights["_conv_stem.weight"], 2), weights, "_bn0"))
    maps, block = [], 0
    for repeats, _k, stride, expansion, _out in STAGES:
        for r in range(repeats):
            p = f"_blocks.{block}"
            h = x
            if expansion != 1:
                h = relu6(batch_norm(conv(h, weights[f"{p}._expand_conv.weight"], 1), weights, f"{p}._bn0"))
            s = stride if r == 0 else 1
            h = relu6(batch_norm(conv(h, weights[f"{p}._depthwise_conv.weight"], s, depthwise=True), weights, f"{p}._bn1"))
            h = batch_norm(conv(h, weights[f"{p}._project_conv.weight"], 1), weights, f"{p}._bn2")
            x = h + x if h.shape == x.shape and s == 1 else h
            block += 1
        maps.append(x)
    return maps


def tokens(weights, pixels):
    m = stage_maps(weights, pixels)[-1]
    return m.reshape(m.shape[0], m.shape[1], -1).transpose(0, 2, 1)


def grasp(weights, demos):
    sys.argv = [sys.argv[0], demos]
    from first_frame_grasp import cross_validated_error, grasp_point
    from first_frame_side import CAMERAS, demo_paths, read_episode

    feats, targets, arms = {}, [], []
    for path in demo_paths("efficientnet_reference.py grasp WEIGHTS"):
        first, actions = read_episode(path)
        arm, point = grasp_point(actions)
        arms.append(arm)
        targets.append(point)
        pixels = np.stack([first[c] for c in CAMERAS]).astype(np.float64).transpose(0, 3, 1, 2) / 255.0
        maps = stage_maps(weights, pixels)
        for stage in (2, 3, 4):
            for i, c in enumerate(CAMERAS):
                feats.setdefault((stage, c), []).append(maps[stage][i].ravel())
    y, arms = np.stack(targets), np.array(arms)
    print(f"{len(y)} episodes; grasp points spread {100 * y.std(0)} cm (x, y)")
    for (stage, c), rows in sorted(feats.items()):
        err, mean = cross_validated_error(np.stack(rows), y, arms)
        width = STAGES[stage][4]
        print(f"stage {stage} ({width} wide) {c}: held-out error {err:.1f} cm (the arm's mean grasp point: {mean:.1f} cm)")


def read_weights(path):
    return {k: v.astype(np.float64) for k, v in read_safetensors(path).items()}


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "tokens":
        out = tokens(read_weights(sys.argv[2]), np.load(sys.argv[3]).astype(np.float64))
        np.save(sys.argv[4], out.astype(np.float32))
    elif len(sys.argv) == 4 and sys.argv[1] == "grasp":
        grasp(read_weights(sys.argv[2]), sys.argv[3])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
