#!/usr/bin/env python3
"""Opens a `tenma export lerobot` folder with LeRobot's own loader and checks it against the MCAP
episodes it was made from.

The source values come from the MCAP files themselves, decoded with the reference `mcap` and
`mcap-ros2-support` readers (not from the export, and not through our Rust reader), so the check
covers the whole path: our MCAP writer, our exporter, LeRobot's reader. Checked: frame and
episode counts, episode boundaries, task strings, timestamps, and that every state, action and
camera pixel LeRobot returns equals the recorded one; and that meta/stats.json holds what LeRobot's
own `compute_stats` (per episode, then `aggregate_stats`) makes of the same source values.
Exits non-zero on any mismatch.

    scripts/lerobot_check.py DATASET --demos DEMOS
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def read_mcap(path):
    """(metadata, proprio [T, P], action [T, A], {camera: uint8 [T, H, W, 3]}) of one episode."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["episode"]
        cameras = json.loads(meta["cameras"])
        proprio, action, images = [], [], {c: [] for c in cameras}
        for m in reader.iter_decoded_messages(log_time_order=True):
            topic, msg = m.channel.topic, m.decoded_message
            if topic == "/proprio":
                proprio.append(np.array(msg.position, dtype=np.float32))
            elif topic == "/action":
                action.append(np.array(msg.position, dtype=np.float32))
            elif topic.startswith("/camera/"):
                rgb = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.width, 3)
                images[topic.removeprefix("/camera/")].append(rgb)
    return meta, np.stack(proprio), np.stack(action), {c: np.stack(v) for c, v in images.items()}


def check(dataset_dir, demos_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    problems = []

    def expect(ok, what):
        if not ok:
            problems.append(what)

    files = sorted(Path(demos_dir).glob("*.mcap"))
    source = [read_mcap(f) for f in files]
    ds = LeRobotDataset(repo_id="tenma/smoke", root=dataset_dir)
    total = sum(len(p) for _, p, _, _ in source)
    print(f"LeRobotDataset: {ds.num_episodes} episodes, {ds.num_frames} frames, fps {ds.fps}, "
          f"features {sorted(ds.features)}")
    expect(ds.num_episodes == len(source), f"{ds.num_episodes} episodes, {len(source)} MCAP files")
    expect(len(ds) == total, f"{len(ds)} frames, the MCAP files hold {total}")

    start = 0
    for e, (f, (meta, proprio, action, images)) in enumerate(zip(files, source)):
        n = len(proprio)
        ep = ds.meta.episodes[e]
        bounds = (ep["dataset_from_index"], ep["dataset_to_index"], ep["length"])
        expect(bounds == (start, start + n, n), f"episode {e} ({f.name}): bounds {bounds}, expected {(start, start + n, n)}")
        expect(list(ep["tasks"]) == [meta["prompt"]], f"episode {e}: tasks {ep['tasks']}, prompt {meta['prompt']!r}")
        mismatched = set()
        for k in range(n):
            item = ds[start + k]
            if item["task"] != meta["prompt"]:
                mismatched.add(f"task {item['task']!r}")
            if (item["episode_index"].item(), item["frame_index"].item(), item["index"].item()) != (e, k, start + k):
                mismatched.add("episode_index/frame_index/index")
            if abs(item["timestamp"].item() - k / ds.fps) > 1e-4:
                mismatched.add(f"timestamp {item['timestamp'].item()} at frame {k}")
            if not np.array_equal(item["observation.state"].numpy(), proprio[k]):
                mismatched.add("observation.state")
            if not np.array_equal(item["action"].numpy(), action[k]):
                mismatched.add("action")
            for camera, frames in images.items():
                # LeRobot returns images as float CHW in [0, 1] (PIL -> ToTensor: byte / 255).
                pixels = (item[f"observation.images.{camera}"].numpy() * 255).round().astype(np.uint8)
                if not np.array_equal(pixels.transpose(1, 2, 0), frames[k]):
                    mismatched.add(f"observation.images.{camera}")
        for m in sorted(mismatched):
            problems.append(f"episode {e} ({f.name}): {m} differs from the MCAP")
        print(f"episode {e} ({f.name}): frames {start}..{start + n}, task {meta['prompt']!r}, "
              f"{n} frames x (state {proprio.shape[1]}, action {action.shape[1]}, "
              f"{len(images)} cameras {next(iter(images.values())).shape[1:3]}): "
              f"{'equal' if not mismatched else 'DIFFERENT'}")
        start += n

    problems += check_action_chunks(dataset_dir, ds.fps, source)
    problems += check_stats(ds, source)
    return problems


def check_action_chunks(dataset_dir, fps, source):
    """What a policy's data loader asks for: 3-step action chunks (`delta_timestamps`), padded
    past an episode's end. Checked at every episode's last two frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="tenma/smoke", root=dataset_dir,
                        delta_timestamps={"action": [k / fps for k in range(3)]})
    problems, start = [], 0
    for e, (_, proprio, action, _) in enumerate(source):
        n = len(proprio)
        for k in (n - 2, n - 1):
            item = ds[start + k]
            want = action[[min(k + d, n - 1) for d in range(3)]]
            pad = [k + d >= n for d in range(3)]
            if not np.array_equal(item["action"].numpy(), want) or item["action_is_pad"].tolist() != pad:
                problems.append(f"episode {e} frame {k}: action chunk or padding {item['action_is_pad'].tolist()} differs")
        start += n
    print(f"action chunks (delta_timestamps 0, 1/fps, 2/fps): {'as recorded, padded at episode ends' if not problems else 'DIFFERENT'}")
    return problems


def check_stats(ds, source):
    """Compares stats.json with LeRobot's statistics of the source arrays, computed as its
    `save_episode` does: `compute_episode_stats` per episode (images: the sampled frames, / 255),
    then `aggregate_stats`. The arrays are given to it as float64: on float32 arrays LeRobot
    accumulates in float32 (std from E[x^2] - E[x]^2 loses digits where |mean| >> std), which
    would compare float32 rounding rather than the computation."""
    from lerobot.datasets.compute_stats import aggregate_stats, get_feature_stats, sample_indices

    tasks = []
    episodes, start = [], 0
    for e, (meta, proprio, action, images) in enumerate(source):
        n = len(proprio)
        if meta["prompt"] not in tasks:
            tasks.append(meta["prompt"])
        scalars = {
            "timestamp": (np.arange(n) / ds.fps).astype(np.float32),
            "frame_index": np.arange(n),
            "episode_index": np.full(n, e),
            "index": np.arange(start, start + n),
            "task_index": np.full(n, tasks.index(meta["prompt"])),
        }
        stats = {k: get_feature_stats(v.astype(np.float64), axis=0, keepdims=True) for k, v in scalars.items()}
        stats["observation.state"] = get_feature_stats(proprio.astype(np.float64), axis=0, keepdims=False)
        stats["action"] = get_feature_stats(action.astype(np.float64), axis=0, keepdims=False)
        for camera, frames in images.items():
            # float64, not LeRobot's uint8: its running stats square uint8 pixels, which wrap
            # around at 256 (0.4.4 gives std 0 for pixels of 0 and 200), and we write the true std.
            sampled = frames[sample_indices(n)].transpose(0, 3, 1, 2).astype(np.float64)
            s = get_feature_stats(sampled, axis=(0, 2, 3), keepdims=True)
            stats[f"observation.images.{camera}"] = {
                k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in s.items()
            }
        episodes.append(stats)
        start += n
    expected = aggregate_stats(episodes)
    problems = []
    for feature in sorted(expected):
        ours = ds.meta.stats[feature]
        worst = 0.0
        for key, want in sorted(expected[feature].items()):
            got = np.asarray(ours.get(key), dtype=np.float64)
            want = np.asarray(want, dtype=np.float64)
            if got.shape != want.shape:
                problems.append(f"stats.json {feature}/{key}: shape {got.shape}, LeRobot's {want.shape}")
                continue
            tol = 1e-9 + 1e-7 * np.abs(want)
            worst = max(worst, float(np.max(np.abs(got - want))))
            if np.any(np.abs(got - want) > tol):
                problems.append(f"stats.json {feature}/{key}: {got.ravel()[:4]}..., LeRobot's {want.ravel()[:4]}...")
        print(f"stats {feature}: {sorted(ours)} agree with LeRobot's compute_stats (largest difference {worst:.2e})")
    return problems


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="the folder `tenma export lerobot --out` wrote")
    parser.add_argument("--demos", required=True, help="the MCAP folder it was exported from")
    args = parser.parse_args()
    problems = check(args.dataset, args.demos)
    for p in problems:
        print("MISMATCH:", p)
    print("lerobot_check:", "FAILED" if problems else "OK: LeRobot 0.4.4 reads the MCAP values back exactly")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
