#!/usr/bin/env python3
"""Do pick_cup's first-frame images say where the cup is? A linear read-out of the grasp point.

The companion of first_frame_side.py (which reads the arm): the target is where the expert's
active arm closes its gripper, (x, y) of its end-effector target at the first action whose
gripper command drops below 0.5, a stand-in for the cup's position on the table. A ridge
regression on first-frame pixels (or, with `--features FILE` from `tenma readout`, on a trained
Tenma's tokens) predicts it with 5-fold cross-validation over episodes; its held-out error is
compared with aiming at the mean grasp point of the episodes with the same arm. A read-out no
better than that means the input does not hold the cup's position linearly.

    scripts/analysis/first_frame_grasp.py DEMOS_DIR [--features FILE]
"""

import sys

import numpy as np

from first_frame_side import ARM_OFFSETS, CAMERAS, active_arm, demo_paths, features_by_episode, read_episode

GRIPPER = 9  # an arm's gripper command within its ten action values


def grasp_point(actions):
    """The active arm (0 left, 1 right) and (x, y) of its target where its gripper first closes."""
    arm = active_arm(actions)
    off = ARM_OFFSETS[arm]
    closed = np.flatnonzero(actions[:, off + GRIPPER] < 0.5)
    if len(closed) == 0:
        raise ValueError("the gripper never closes")
    return arm, actions[closed[0], off:off + 2]


def cross_validated_error(x, y, arms, folds=5, lams=(1e-1, 1.0, 10.0, 100.0)):
    """Held-out RMS error (cm) of ridge regression at its best penalty, and of the training mean
    of the episodes with the same arm (what a policy that knows only the arm would aim at).
    The penalty is chosen on the same folds it is scored on, so the error is slightly optimistic
    (the best of four)."""
    best, baseline = np.inf, []
    for lam in lams:
        errors = []
        for k in range(folds):
            test = np.arange(len(y)) % folds == k
            mu, sd = x[~test].mean(0), x[~test].std(0) + 1e-3
            a, b = (x[~test] - mu) / sd, (x[test] - mu) / sd
            ym = y[~test].mean(0)
            # Dual form: fewer episodes than features.
            alpha = np.linalg.solve(a @ a.T + lam * a.shape[1] / 1000 * np.eye(len(a)), y[~test] - ym)
            errors.append(((b @ (a.T @ alpha) + ym - y[test]) ** 2).sum(1))
            if lam == lams[0]:
                arm_mean = np.stack([y[~test & (arms == a)].mean(0) for a in (0, 1)])
                baseline.append(((arm_mean[arms[test]] - y[test]) ** 2).sum(1))
        best = min(best, float(np.sqrt(np.concatenate(errors).mean())))
    return 100 * best, 100 * float(np.sqrt(np.concatenate(baseline).mean()))


def main():
    paths = demo_paths("first_frame_grasp.py")
    pixels, targets, arms = {c: [] for c in CAMERAS}, [], []
    for path in paths:
        first, actions = read_episode(path)
        arm, point = grasp_point(actions)
        arms.append(arm)
        targets.append(point)
        for c in CAMERAS:
            pixels[c].append(first[c].astype(np.float32).ravel() / 255.0)
    y, arms = np.stack(targets), np.array(arms)
    print(f"{len(y)} episodes; grasp points spread {100 * y.std(0)} cm (x, y)")
    if len(sys.argv) == 4:
        feats, order = features_by_episode(sys.argv[3], paths)
        inputs = {f"{kind} {c}": feats[f"{kind}.{i}"][order] for kind in ("stem", "encoder") for i, c in enumerate(CAMERAS)}
    else:
        inputs = {f"pixels {c}": np.stack(pixels[c]) for c in CAMERAS}
        inputs["pixels, all four"] = np.concatenate([np.stack(pixels[c]) for c in CAMERAS], 1)
    for name, x in inputs.items():
        err, mean = cross_validated_error(x.astype(np.float64), y, arms)
        print(f"{name}: held-out error {err:.1f} cm (the arm's mean grasp point: {mean:.1f} cm)")


if __name__ == "__main__":
    main()
