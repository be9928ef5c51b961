# Tenma-sim entry points. `just` with no argument lists them.

set shell := ["bash", "-euo", "pipefail", "-c"]

# Where cargo builds (CARGO_TARGET_DIR if set).
target := env("CARGO_TARGET_DIR", "target")

# Mesa's llvmpipe rasterizes in the rendering thread: its rasterizer threads race with it
# (segfaults seen here; `tenma` sets the same itself, see harness/src/main.rs). For the tests.
export LP_NUM_THREADS := env("LP_NUM_THREADS", "0")

default:
    @just --list

# Install system packages, the MuJoCo 3.17.0 library and `just` (idempotent, quick when done).
setup:
    @bash scripts/setup.sh

# Check formatting and lints, run every test (unit and integration tests against the real
# MuJoCo, renderer and files), then `eval-all smoke` end to end with the test build's binary,
# whose bounds' episodes must end as results/smoke/episodes.csv's.
test: setup lint-format
    just _with-clippy cargo test --workspace
    rm -rf {{target}}/eval-all-smoke
    just _eval-all {{target}}/debug/tenma smoke {{target}}/eval-all-smoke --allow-dirty
    python3 scripts/check_episodes.py results/smoke/episodes.csv {{target}}/eval-all-smoke/eval/episodes.jsonl

# rustfmt with the workspace's rustfmt.toml (max width 100); `cargo fmt --all` applies it.
lint-format:
    cargo fmt --all --check

# Clippy with warnings as errors on the workspace crates, without building the tests.
lint: lint-format
    just _with-clippy cargo test --workspace --no-run

# Runs a cargo command with clippy-driver compiling the workspace crates (as `cargo clippy`
# does, which hands it its flags in CLIPPY_ARGS): the lints come with the test build itself,
# where `cargo clippy` would first check every dependency a second time.
_with-clippy *cmd:
    CLIPPY_ARGS="-Dwarnings__CLIPPY_HACKERY__" RUSTC_WORKSPACE_WRAPPER=clippy-driver {{cmd}}

# Build the release binary.
build: setup
    cargo build --release -p harness

# Render the four cameras of the bare scene into one PNG.
render out="results/scene.png" seed="0": build
    {{target}}/release/tenma render --scene bimanual --seed {{seed}} --out {{out}}

# Contact sheets of every (task, variant): reset and three moments of the expert's episode; and
# one of the pretraining embodiments, their cameras at reach's reset and after its expert.
contact-sheets seed="0": build
    mkdir -p results/contact_sheets
    for t in pick_cup pour place_pan stirring; do for v in in_distribution object_shift scene_shift; do \
        {{target}}/release/tenma render --task $t --variant $v --seed {{seed}} --size 128 --out results/contact_sheets/${t}_${v}.png; \
    done; done
    {{target}}/release/tenma render --scene embodiments --seed {{seed}} --size 128 --out results/contact_sheets/embodiments.png

# Scripted-expert success per (task, variant) over `episodes` seeds.
expert-check episodes="100": build
    {{target}}/release/tenma expert-check --episodes {{episodes}} --csv results/expert_check.csv

# Record expert demonstrations as MCAP: `just demos pick_cup in_distribution 50 data/demos`.
demos task variant episodes out: build
    {{target}}/release/tenma demos --task {{task}} --variant {{variant}} --episodes {{episodes}} --out {{out}}

# LeRobot interop: records smoke demos, exports them with `tenma export lerobot` and opens the
# export with LeRobot 0.4.4's LeRobotDataset (scripts/lerobot_check.py), checking every value
# against the MCAP source. LeRobot (with PyPI's torch, several GB) goes into .venv-interop.
test-interop: build
    just _interop {{target}}/release/tenma {{target}}/interop

_interop bin dir:
    if ! .venv-interop/bin/python -c 'import lerobot, mcap_ros2' 2>/dev/null; then \
        python3 -m venv .venv-interop && nice -n 10 .venv-interop/bin/pip install --progress-bar off \
            lerobot==0.4.4 mcap==1.6.0 mcap-ros2-support==0.6.0; fi
    rm -rf {{dir}}
    {{bin}} demos --task pick_cup --episodes 2 --image-size 32 --out {{dir}}/demos
    {{bin}} demos --task pour --episodes 1 --image-size 32 --out {{dir}}/demos
    {{bin}} export lerobot --demos {{dir}}/demos --out {{dir}}/lerobot
    HF_HUB_OFFLINE=1 .venv-interop/bin/python scripts/lerobot_check.py {{dir}}/lerobot --demos {{dir}}/demos

# Benchmarks: `just bench env`, `just bench policy` (quick and paper sizes; with a PyTorch reference
# when $TENMA_BENCH_PYTHON names a python with torch). Ratios are measured in one run.
bench what="env": build
    {{target}}/release/tenma bench {{what}}

# The optional PyTorch reference for `just bench policy`: torch (PyPI, several GB with its CUDA
# libraries, unused on CPU) in .venv-bench; then `TENMA_BENCH_PYTHON=.venv-bench/bin/python`.
bench-venv:
    python3 -m venv .venv-bench
    .venv-bench/bin/pip install --progress-bar off torch numpy
    .venv-bench/bin/python -c 'import torch; print("torch", torch.__version__)'

# Train on recorded demos: `just train smoke data/demos results/runs/train-smoke` (resumes).
train profile demos out: build
    {{target}}/release/tenma train --profile {{profile}} --demos {{demos}} --out {{out}}

# The main job: demos -> train -> eval -> report for a profile, into
# results/runs/<profile>-<date>-<rev>/ (re-run the same command to resume). It refuses a tree
# with uncommitted changes unless given --allow-dirty: `just eval-all quick "" --allow-dirty`.
eval-all profile="quick" out="" *flags: build
    just _eval-all {{target}}/release/tenma {{profile}} "{{out}}" {{flags}}

_eval-all bin profile out *flags:
    {{bin}} eval-all --profile {{profile}} {{ if out == "" { "" } else { "--out " + out } }} {{flags}}

# Open a Rerun recording of a failed episode in the viewer; without a display, print what it holds.
replay file:
    @if [ -n "${DISPLAY:-}${WAYLAND_DISPLAY:-}" ]; then python3 -m rerun "{{file}}"; else \
        echo "no display: what {{file}} holds (open it with 'rerun {{file}}' where there is one)"; \
        python3 -m rerun rrd stats "{{file}}" && python3 -m rerun rrd print "{{file}}"; fi
