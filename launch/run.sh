#!/usr/bin/env bash
# The main job: multi-process ADRL training with N actors (one per camera view) on the
# embedded CPU-sized default config. Installs what it needs on first use.
#   launch/run.sh 4                      # 4 views, default config
#   launch/run.sh 4 --config configs/paper.toml --run-id my-run
#   launch/run.sh 4 --set env.task=walker-wall
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
actors="${1:-4}"
[[ "$actors" =~ ^[0-9]+$ ]] || { echo "usage: launch/run.sh N [adrl train options]   (N = number of views, 1-4)" >&2; exit 2; }
shift || true
. launch/setup.sh
adrl_build -p adrl
exec ./target/release/adrl train --actors "$actors" "$@"
