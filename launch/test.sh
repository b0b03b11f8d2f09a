#!/usr/bin/env bash
# The test command: installs what it needs, checks formatting and lints, builds, and runs
# every test (unit tests and the multi-process system tests in tests/).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
. launch/setup.sh
echo "[test.sh] cargo fmt --check" >&2
cargo fmt --all -- --check
echo "[test.sh] cargo clippy (warnings are errors)" >&2
if [ -x target/release/adrl ]; then
  cargo clippy --release --workspace --all-targets --quiet -- -D warnings
else
  echo "[test.sh] first build: about 7 minutes on 2 cores (most of it the libtorch bindings); cargo lists each crate" >&2
  cargo clippy --release --workspace --all-targets -- -D warnings
fi
echo "[test.sh] building the adrl binary the system tests start" >&2
adrl_build -p adrl
echo "[test.sh] cargo test" >&2
# One test at a time: the system tests start 2-5 processes each on a 2-core machine.
cargo test --release --workspace "$@" -- --test-threads=1
