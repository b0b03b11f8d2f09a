#!/usr/bin/env bash
# The test command: installs what it needs, checks formatting and lints, builds, and runs
# every test (unit tests and the multi-process system tests in tests/).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
. launch/setup.sh
echo "[test.sh] cargo fmt --check" >&2
cargo fmt --all -- --check
echo "[test.sh] cargo clippy (warnings are errors)" >&2
cargo clippy --release --all-targets --quiet -- -D warnings
echo "[test.sh] building the adrl binary the system tests start" >&2
cargo build --release --quiet -p adrl
echo "[test.sh] cargo test" >&2
# One test at a time: the system tests start 2-5 processes each on a 2-core machine.
cargo test --release --workspace "$@" -- --test-threads=1
