#!/usr/bin/env bash
# One-time, idempotent set-up of everything the build and the run need, into
# ignored folders of the repository (.deps/). Fast when already done.
# Source it (`. launch/setup.sh`) to get the environment exported, or run it.
# `--cuda` (or ADRL_CUDA=1): the CUDA build instead, for a GPU machine: the full torch wheel
# with the CUDA libraries it links (about 2.7 GB download, 4.7 GB on disk, once) and the
# build's environment for target/cuda/, so the CPU build in target/ is untouched.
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
LIBTORCH_CUDA_DIR="$DEPS/libtorch-$TORCH_VERSION-cuda"
# Only the word --cuda counts: a script that sources this file passes its own arguments.
ADRL_CUDA="${ADRL_CUDA:-0}"
for _adrl_arg in "$@"; do [ "$_adrl_arg" != "--cuda" ] || ADRL_CUDA=1; done
unset _adrl_arg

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

# The CUDA build's libtorch: the same wheel with its dependencies (cuBLAS, cuDNN, NCCL, ...),
# which libtorch_cuda.so finds through its own rpath inside the --target folder.
if [ "$ADRL_CUDA" = 1 ] && [ ! -f "$LIBTORCH_CUDA_DIR/.complete" ]; then
  say "installing libtorch $TORCH_VERSION with CUDA (about 2.7 GB download, 4.7 GB on disk, once) into ${LIBTORCH_CUDA_DIR#$ADRL_ROOT/}"
  rm -rf "$LIBTORCH_CUDA_DIR"
  "${PIP[@]}" install --target "$LIBTORCH_CUDA_DIR" "torch==$TORCH_VERSION" \
    || fail "pip could not install torch==$TORCH_VERSION with its CUDA libraries; check that PyPI is reachable and rerun"
  [ -f "$LIBTORCH_CUDA_DIR/torch/lib/libtorch_cuda.so" ] || fail "torch wheel has no lib/libtorch_cuda.so"
  touch "$LIBTORCH_CUDA_DIR/.complete"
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

# Headless rendering through Mesa's EGL (llvmpipe on CPU); fontconfig and a font for plots;
# nftables for the lossy-link test between network namespaces (tests/multihost.rs).
missing=()
for p in libegl1 libegl-mesa0 libgl1-mesa-dri libfontconfig1-dev fonts-dejavu-core pkg-config nftables; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]} with apt (headless EGL rendering, plot fonts, nftables)"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null \
    || fail "apt could not install ${missing[*]}; install them by hand and rerun"
fi

export LIBTORCH="$LIBTORCH_DIR/torch"
if [ "$ADRL_CUDA" = 1 ]; then
  # RUSTFLAGS replaces .cargo/config.toml's rustflags: the same rpaths, to the CUDA libtorch
  # (binaries in target/cuda/release/, tests one folder deeper). ADRL_CUDA=1 makes
  # launch/build.rs link libtorch_cuda into the adrl binary although no symbol of it is
  # called (--as-needed would drop it; its kernels register themselves when it loads).
  export LIBTORCH="$LIBTORCH_CUDA_DIR/torch"
  export CARGO_TARGET_DIR="$ADRL_ROOT/target/cuda"
  export ADRL_CUDA
  _adrl_rpath=""
  for _up in ../../.. ../../../..; do
    _adrl_rpath+="${_adrl_rpath:+:}\$ORIGIN/$_up/.deps/libtorch-$TORCH_VERSION-cuda/torch/lib:\$ORIGIN/$_up/.deps/mujoco-$MUJOCO_VERSION/lib"
  done
  export RUSTFLAGS="-C link-arg=-Wl,-rpath,$_adrl_rpath"
  unset _adrl_rpath _up
  say "CUDA build: cargo builds into target/cuda/ (the CPU build in target/ is untouched); check it with target/cuda/release/adrl doctor"
fi
export MUJOCO_DYNAMIC_LINK_DIR="$MUJOCO_DIR/lib"
# The binaries carry rpaths (.cargo/config.toml, or RUSTFLAGS above); this covers tools run outside cargo too.
export LD_LIBRARY_PATH="$LIBTORCH/lib:$MUJOCO_DYNAMIC_LINK_DIR${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# Fewer malloc trims: measured ~30% faster large train steps with libtorch.
export GLIBC_TUNABLES="${GLIBC_TUNABLES:-glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=17179869184}"
export ADRL_ROOT

# `cargo build` with visible progress the first time (libtorch's bindings take minutes and a
# quiet build looks stuck), quiet once the tree has been built.
adrl_build() {
  if [ -x "${CARGO_TARGET_DIR:-$ADRL_ROOT/target}/release/adrl" ]; then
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
