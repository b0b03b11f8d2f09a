#!/usr/bin/env bash
# The Python peer of `adrl bench --peer`: its own venv in .deps/peer-venv with the full
# torch 2.13.0 wheel (Python's `import torch` needs the CUDA libraries too: ~2.7 GB
# download, ~5 minutes once) and mujoco 3.17.0. Not needed for training or the tests.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
venv=.deps/peer-venv
if [ -f "$venv/.complete" ]; then exit 0; fi
echo "[setup-peer] installing torch==2.13.0 and mujoco==3.17.0 into $venv (large, once)" >&2
rm -rf "$venv"
python3 -m venv "$venv" || { echo "[setup-peer] error: python3 -m venv failed; install python3-venv" >&2; exit 1; }
PIP_ROOT_USER_ACTION=ignore "$venv/bin/pip" install -q --disable-pip-version-check torch==2.13.0 mujoco==3.17.0 \
  || { echo "[setup-peer] error: pip could not install torch/mujoco; check that PyPI is reachable" >&2; exit 1; }
touch "$venv/.complete"
