#!/usr/bin/env bash
# Which arm a pick_cup checkpoint's sampled first chunk moves, against the demonstrated one, on
# three sets of first-frame windows: the run's training demos, the same with every window given
# one episode's proprioception (`--same-proprio`: what is left is read from the cameras), and
# held-out demos (made beforehand with `tenma demos --task pick_cup --episodes 40 --seed-start
# 1000000 --config CONFIG --out HELDOUT`, in the run's environment).
#
# usage: scripts/analysis/arm_choice.sh RUN CHECKPOINT CONFIG HELDOUT
#   RUN         an eval-all run folder (its demos/ and train/tenma/)
#   CHECKPOINT  a step number (train/tenma/checkpoints/step_N) or `final`
#   CONFIG      the experiment file the run was started with
#   HELDOUT     the folder of held-out pick_cup demos
# TENMA names the tenma binary (default: the one on PATH).
set -euo pipefail
[ $# -eq 4 ] || { sed -n 2,13p "$0" >&2; exit 2; }
run=$1 step=$2 config=$3 heldout=$4
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
tenma="${TENMA:-tenma}"
ckpt="$run/train/tenma/checkpoints/step_$step"
[ "$step" = final ] && ckpt="$run/train/tenma/final"
[ -d "$ckpt" ] || { echo "no checkpoint $ckpt" >&2; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
# The held-out demos through the same experiment, but with their own seeds and count (readout
# reads the episodes the experiment's [demos] names).
count=$(ls "$heldout"/pick_cup_in_distribution_*.mcap | wc -l)
first=$(ls "$heldout"/pick_cup_in_distribution_*.mcap | head -1 | sed 's/.*_0*\([0-9][0-9]*\)\.mcap$/\1/')
# readout DEMOS [ARGS]: the first-chunk arm line for those demos' windows.
readout() {
  "$tenma" readout --config "$config" --checkpoint "$ckpt" --demos "$1" --task pick_cup --out "$tmp/r.safetensors" "${@:2}" >"$tmp/log" 2>&1 \
    || { cat "$tmp/log" >&2; exit 1; }
  python3 "$here/first_frame_side.py" "$1" --features "$tmp/r.safetensors" | sed -n 2p
}
# Assigned before printing, so that a failed read-out stops the script (set -e).
line=$(readout "$run/demos"); echo "training: $line"
line=$(readout "$run/demos" --same-proprio); echo "same-proprio: $line"
line=$(readout "$heldout" --set demos.task_episodes.pick_cup="$count" --set demos.seed_start="$first"); echo "held-out: $line"
