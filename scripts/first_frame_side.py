#!/usr/bin/env python3
"""Do pick_cup's first-frame images say which arm the expert uses? A linear read-out on pixels.

A check of the data, independent of our Rust stack: reads pick_cup demos with the reference mcap
readers, labels each episode by the arm whose end-effector target moves most over its first 14
actions (the approach), and fits L2-regularised logistic regression on each camera's
first-frame pixels, and on all four, with 5-fold cross-validation over episodes. If a linear
model reads the arm from a held-out scene's first frame, the information a policy needs for
its first decision is in the images.

    scripts/first_frame_side.py DEMOS_DIR
"""

import glob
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


def main():
    paths = sorted(glob.glob(f"{sys.argv[1]}/pick_cup_in_distribution_*.mcap"))
    if not paths:
        sys.exit(f"no pick_cup_in_distribution_*.mcap in {sys.argv[1]}")
    pixels, labels = {c: [] for c in CAMERAS}, []
    for path in paths:
        first, actions = read_episode(path)
        end = min(APPROACH, len(actions) - 1)
        moved = [np.linalg.norm(actions[end, k:k + 3] - actions[0, k:k + 3]) for k in ARM_OFFSETS]
        labels.append(int(np.argmax(moved)))
        for c in CAMERAS:
            pixels[c].append(first[c].astype(np.float32).ravel() / 255.0)
    y = np.array(labels)
    print(f"{len(y)} episodes, right arm in {y.mean():.0%}; chance accuracy {max(y.mean(), 1 - y.mean()):.2f}")
    for c in CAMERAS:
        print(f"{c}: held-out accuracy {cross_validated_accuracy(np.stack(pixels[c]), y):.3f}")
    every = np.concatenate([np.stack(pixels[c]) for c in CAMERAS], 1)
    print(f"all four: held-out accuracy {cross_validated_accuracy(every, y):.3f}")


if __name__ == "__main__":
    main()
