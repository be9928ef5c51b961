#!/usr/bin/env python3
"""Do pick_cup's first-frame images say which arm the expert uses? A linear read-out on pixels.

A check of the data, independent of our Rust stack: reads pick_cup demos with the reference mcap
readers, labels each episode by the arm whose end-effector target moves most over its first 14
actions (the approach), and fits L2-regularised logistic regression on each camera's
first-frame pixels, and on all four, with 5-fold cross-validation over episodes. If a linear
model reads the arm from a held-out scene's first frame, the information a policy needs for
its first decision is in the images.

    scripts/analysis/first_frame_side.py DEMOS_DIR [--features FILE]

With `--features FILE` (written by `tenma readout`) it fits the same read-out on a trained
Tenma's tokens at those first frames instead: each camera's tokens as they enter the encoder
(`stem`) and the encoder's output at them (`encoder`), matching episodes by seed.
"""

import glob
import json
import struct
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

CAMERAS = ["high", "low", "left_wrist", "right_wrist"]
APPROACH = 14
# Each arm's ten action values start with its end-effector position (x, y, z).
ARM_OFFSETS = (0, 10)


def read_episode(path):
    """(first image per camera, actions [T, 20]); only the first image of each camera is decoded."""
    first, actions = {}, []
    factory, decoders = DecoderFactory(), {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            topic = channel.topic
            cam = topic[len("/camera/"):] if topic.startswith("/camera/") else None
            if (cam is None and topic != "/action") or cam in first:
                continue
            if topic not in decoders:
                decoders[topic] = factory.decoder_for(channel.message_encoding, schema)
            msg = decoders[topic](message.data)
            if cam is None:
                actions.append(np.array(msg.position))
            else:
                first[cam] = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)
    return first, np.stack(actions)


def active_arm(actions):
    """0 (left) or 1 (right): the arm whose end-effector target moves most over the approach."""
    end = min(APPROACH, len(actions) - 1)
    moved = [np.linalg.norm(actions[end, k:k + 3] - actions[0, k:k + 3]) for k in ARM_OFFSETS]
    return int(np.argmax(moved))


def cross_validated_accuracy(x, y, folds=5, lam=1e-2, iters=400, lr=0.5):
    """Mean held-out accuracy of logistic regression (full-batch gradient descent)."""
    accuracies = []
    for k in range(folds):
        test = np.arange(len(y)) % folds == k
        mu, sd = x[~test].mean(0), x[~test].std(0) + 1e-3
        a, b = (x[~test] - mu) / sd, (x[test] - mu) / sd
        w, bias = np.zeros(a.shape[1]), 0.0
        step = lr / np.sqrt(a.shape[1] / 1000)
        for _ in range(iters):
            p = 1 / (1 + np.exp(-(a @ w + bias)))
            w -= step * (a.T @ (p - y[~test]) / len(a) + lam * w)
            bias -= lr * (p - y[~test]).mean()
        accuracies.append(((b @ w + bias > 0) == y[test]).mean())
    return float(np.mean(accuracies))


def read_safetensors(path):
    """{name: array} of a safetensors file (little-endian header length, JSON header, data)."""
    dtypes = {"F32": np.float32, "U32": np.uint32, "F16": np.float16}
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        lo, hi = t["data_offsets"]
        out[name] = np.frombuffer(data[lo:hi], dtypes[t["dtype"]]).reshape(t["shape"])
    return out


def demo_paths(script):
    """The pick_cup demos named by `script DEMOS_DIR [--features FILE]`, in seed order."""
    if len(sys.argv) not in (2, 4) or (len(sys.argv) == 4 and sys.argv[2] != "--features"):
        sys.exit(f"usage: {script} DEMOS_DIR [--features FILE]")
    paths = sorted(glob.glob(f"{sys.argv[1]}/pick_cup_in_distribution_*.mcap"))
    if not paths:
        sys.exit(f"no pick_cup_in_distribution_*.mcap in {sys.argv[1]}")
    return paths


def features_by_episode(path, episodes):
    """`tenma readout`'s features at `path`, and the row of each of the `episodes` (by seed)."""
    feats = read_safetensors(path)
    seeds = [int(p.rsplit("_", 1)[1].split(".")[0]) for p in episodes]
    row = {int(s): i for i, s in enumerate(feats["seed"])}
    missing = [s for s in seeds if s not in row]
    if missing:
        sys.exit(f"{path} has no features for seeds {missing[:5]}")
    return feats, [row[s] for s in seeds]


def main():
    paths = demo_paths("first_frame_side.py")
    pixels, labels = {c: [] for c in CAMERAS}, []
    for path in paths:
        first, actions = read_episode(path)
        labels.append(active_arm(actions))
        for c in CAMERAS:
            pixels[c].append(first[c].astype(np.float32).ravel() / 255.0)
    y = np.array(labels)
    print(f"{len(y)} episodes, right arm in {y.mean():.0%}; chance accuracy {max(y.mean(), 1 - y.mean()):.2f}")
    if len(sys.argv) == 4:
        feats, order = features_by_episode(sys.argv[3], paths)
        if "chunk" in feats:
            # The model's first chunk on its own training windows against the demonstrated one.
            arm = lambda c: np.argmax([np.linalg.norm(c[:, -1, k:k + 3] - c[:, 0, k:k + 3], axis=1) for k in ARM_OFFSETS], axis=0)
            sampled, demo = arm(feats["chunk"][order]), arm(feats["demo_chunk"][order])
            print(f"sampled first chunk moves the demo chunk's arm on {(sampled == demo).sum()}/{len(y)} windows "
                  f"(right arm in {sampled.mean():.0%}); demo chunk's arm = episode label on {(demo == y).sum()}/{len(y)}")
        if "encoder.proprio" in feats:
            acc = cross_validated_accuracy(feats["encoder.proprio"][order].astype(np.float64), y)
            print(f"encoder proprio token: held-out accuracy {acc:.3f}")
        for kind in ("stem", "encoder"):
            for i, c in enumerate(CAMERAS):
                acc = cross_validated_accuracy(feats[f"{kind}.{i}"][order].astype(np.float64), y)
                print(f"{kind} {c}: held-out accuracy {acc:.3f}")
        return
    for c in CAMERAS:
        print(f"{c}: held-out accuracy {cross_validated_accuracy(np.stack(pixels[c]), y):.3f}")
    every = np.concatenate([np.stack(pixels[c]) for c in CAMERAS], 1)
    print(f"all four: held-out accuracy {cross_validated_accuracy(every, y):.3f}")


if __name__ == "__main__":
    main()
