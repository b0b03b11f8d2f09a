#!/usr/bin/env bash
# One-time, idempotent set-up of everything the build and the run need, into
# ignored folders of the repository (.deps/). Fast when already done.
# Source it (`. launch/setup.sh`) to get the environment exported, or run it.
# Options are restored at the end, so sourcing leaves the caller's shell as it was.
# ($(set +o) would not do: command substitution drops errexit.)
_adrl_opts="$-"; _adrl_pipefail=0; shopt -qo pipefail && _adrl_pipefail=1
set -euo pipefail

ADRL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEPS="$ADRL_ROOT/.deps"
TORCH_VERSION="2.13.0"          # what tch 0.26 expects; the LIBTORCH path runs no version check
MUJOCO_VERSION="3.17.0"         # what mujoco-rs 7.0.0+mj-3.17.0 expects
LIBTORCH_DIR="$DEPS/libtorch-$TORCH_VERSION"
MUJOCO_DIR="$DEPS/mujoco-$MUJOCO_VERSION"

say() { printf '[setup] %s\n' "$*" >&2; }
fail() { printf '[setup] error: %s\n' "$*" >&2; exit 1; }

need() { command -v "$1" >/dev/null 2>&1 || fail "'$1' is not installed; $2"; }
need python3 "install Python 3 (with pip)"
need cargo "install Rust with rustup (1.95 or newer)"
export PIP_ROOT_USER_ACTION=ignore   # installs go into .deps/, not the system
PIP=(python3 -m pip --disable-pip-version-check --no-input -q)

mkdir -p "$DEPS"

# libtorch: the CPU part of the torch wheel. The two small nvidia wheels provide
# libcudart/libcupti, which libtorch_cpu.so links although it never calls CUDA here.
if [ ! -f "$LIBTORCH_DIR/.complete" ]; then
  say "installing libtorch $TORCH_VERSION (about 540 MB download, once) into ${LIBTORCH_DIR#$ADRL_ROOT/}"
  rm -rf "$LIBTORCH_DIR"
  "${PIP[@]}" install --no-deps --target "$LIBTORCH_DIR" \
    "torch==$TORCH_VERSION" nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85 \
    || fail "pip could not install torch==$TORCH_VERSION; check that PyPI is reachable and rerun"
  [ -f "$LIBTORCH_DIR/torch/lib/libtorch_cpu.so" ] || fail "torch wheel has no lib/libtorch_cpu.so"
  touch "$LIBTORCH_DIR/.complete"
fi

# MuJoCo: only the shared library from the Python wheel; mujoco-rs ships its own bindings.
if [ ! -f "$MUJOCO_DIR/.complete" ]; then
  say "installing libmujoco $MUJOCO_VERSION into ${MUJOCO_DIR#$ADRL_ROOT/}"
  rm -rf "$MUJOCO_DIR"; mkdir -p "$MUJOCO_DIR/lib" "$DEPS/tmp"
  "${PIP[@]}" download --no-deps -d "$DEPS/tmp" "mujoco==$MUJOCO_VERSION" \
    || fail "pip could not download mujoco==$MUJOCO_VERSION; check that PyPI is reachable and rerun"
  wheel=$(ls "$DEPS"/tmp/mujoco-"$MUJOCO_VERSION"-*.whl | head -n 1)
  python3 - "$wheel" "$MUJOCO_DIR/lib" "$MUJOCO_VERSION" <<'PY'
import sys, zipfile, os
wheel, out, ver = sys.argv[1:]
name = f"mujoco/libmujoco.so.{ver}"
with zipfile.ZipFile(wheel) as z, open(os.path.join(out, f"libmujoco.so.{ver}"), "wb") as f:
    f.write(z.read(name))
PY
  ln -sf "libmujoco.so.$MUJOCO_VERSION" "$MUJOCO_DIR/lib/libmujoco.so"
  rm -rf "$DEPS/tmp"
  touch "$MUJOCO_DIR/.complete"
fi

# Headless rendering through Mesa's EGL (llvmpipe on CPU); fontconfig and a font for plots.
missing=()
for p in libegl1 libegl-mesa0 libgl1-mesa-dri libfontconfig1-dev fonts-dejavu-core pkg-config; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]} with apt (headless EGL rendering, plot fonts)"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null \
    || fail "apt could not install ${missing[*]}; install them by hand and rerun"
fi

export LIBTORCH="$LIBTORCH_DIR/torch"
export MUJOCO_DYNAMIC_LINK_DIR="$MUJOCO_DIR/lib"
# The binaries carry rpaths (see common/build.rs); this covers tools run outside cargo too.
export LD_LIBRARY_PATH="$LIBTORCH/lib:$MUJOCO_DYNAMIC_LINK_DIR${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# Fewer malloc trims: measured ~30% faster large train steps with libtorch.
export GLIBC_TUNABLES="${GLIBC_TUNABLES:-glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=17179869184}"
export ADRL_ROOT

# `cargo build` with visible progress the first time (libtorch's bindings take minutes and a
# quiet build looks stuck), quiet once the tree has been built.
adrl_build() {
  if [ -x "$ADRL_ROOT/target/release/adrl" ]; then
    cargo build --release --quiet "$@"
  else
    printf '[setup] first build: about 7 minutes on 2 cores (most of it compiling the libtorch bindings, torch-sys); cargo shows each crate as it compiles\n' >&2
    cargo build --release "$@"
  fi
}
[[ "$_adrl_opts" == *e* ]] || set +e
[[ "$_adrl_opts" == *u* ]] || set +u
[ "$_adrl_pipefail" = 1 ] || set +o pipefail
unset _adrl_opts _adrl_pipefail
