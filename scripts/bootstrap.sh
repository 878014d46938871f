#!/usr/bin/env bash
# Installs what o2o-audit needs to build and run, and nothing else; safe to run again.
#
#   1. system packages (Debian/apt) when a needed command is missing;
#   2. MuJoCo 3.17.0 for mujoco-rs 7.0.0: a folder in the cache linking the venv's
#      `mujoco==3.17.0` library under its soname and as the unversioned `libmujoco.so`
#      the crate's build script looks for; the MJCF assets of the venv's gymnasium 1.4.0;
#   3. the libtorch 2.13.0 CPU tree for tch 0.26, cut out of the PyPI wheels
#      (torch, nvidia-cuda-runtime, nvidia-cuda-cupti; see shared/notes/toolchain-facts.md),
#      each wheel checked against the sha256 pinned below;
#   4. a generated, git-ignored `.cargo/config.toml` pointing LIBTORCH,
#      MUJOCO_DYNAMIC_LINK_DIR, the rpaths, O2O_AUDIT_GYM_ASSETS and the shared target
#      folder at the user cache, and a `.libtorch` link to the tree.
#
# Everything large lives in the user cache ($O2O_AUDIT_CACHE, default
# ${XDG_CACHE_HOME:-~/.cache}/o2o-audit), keyed by version and hash, so clones, CI reruns
# and `cargo install --path .` share one copy.
#
# With LIBTORCH_USE_PYTORCH=1 (a CUDA torch in the active Python) step 3 is skipped and
# tch takes libtorch from that Python installation.
set -euo pipefail

repo=$(cd "$(dirname "$0")/.." && pwd)
cache=${O2O_AUDIT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/o2o-audit}
target=${CARGO_TARGET_DIR:-$cache/target}
log() { printf 'bootstrap: %s\n' "$*" >&2; }
die() { printf 'bootstrap: error: %s\n' "$*" >&2; exit 1; }

# ---- 1. system packages -------------------------------------------------------------
need_apt=()
command -v python3 >/dev/null 2>&1 || need_apt+=(python3)
python3 -c 'import venv, ensurepip' >/dev/null 2>&1 || need_apt+=(python3-venv)
command -v c++ >/dev/null 2>&1 || need_apt+=(g++)
command -v strip >/dev/null 2>&1 || need_apt+=(binutils)
command -v make >/dev/null 2>&1 || need_apt+=(make)
command -v cargo >/dev/null 2>&1 || die "cargo not found: install Rust with rustup (https://rustup.rs) first"
if [ ${#need_apt[@]} -gt 0 ]; then
  command -v apt-get >/dev/null 2>&1 || die "missing ${need_apt[*]} and no apt-get to install them"
  sudo=; [ "$(id -u)" -eq 0 ] || sudo=sudo
  log "installing ${need_apt[*]} with apt-get"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${need_apt[@]}"
fi

# ---- Python venv: pip for the wheels, and the pinned packages the tests use -----------
# The wheels are pinned for CPython 3.11 (Debian 12's python3).
python=
for cand in python3.11 python3; do
  if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    python=$cand; break
  fi
done
[ -n "$python" ] || die "CPython 3.11 not found (the pinned wheels are cp311): install python3.11"
venv=$cache/venv-py311
if [ ! -x "$venv/bin/python" ]; then
  log "creating Python venv $venv"
  mkdir -p "$cache"
  rm -rf "$venv.tmp.$$"
  "$python" -m venv "$venv.tmp.$$"
  mv "$venv.tmp.$$" "$venv"
fi
py=$venv/bin/python
req=$repo/scripts/python-requirements.txt
req_sha=$(sha256sum "$req" | cut -d' ' -f1)
if [ "$(cat "$venv/.o2o-requirements" 2>/dev/null)" != "$req_sha" ]; then
  mkdir -p "$cache/wheels"
  log "installing the pinned Python packages of $req"
  "$py" -m pip download --quiet --no-deps --only-binary=:all: --require-hashes -r "$req" -d "$cache/wheels"
  "$py" -m pip install --quiet --no-index --find-links "$cache/wheels" --no-deps --require-hashes -r "$req"
  echo "$req_sha" >"$venv/.o2o-requirements"
fi

# ---- 2. MuJoCo -----------------------------------------------------------------------
# The library and the assets stay in the venv (installed from the pinned wheels above);
# the cache folder only links them: libmujoco.so.3.17.0 (the soname binaries NEED, found
# through the rpath) and libmujoco.so (what mujoco-rs's build script links with -lmujoco).
site=$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
mj_lib=$site/mujoco/libmujoco.so.3.17.0
[ -f "$mj_lib" ] || die "$mj_lib missing: the venv's mujoco==3.17.0 is not installed (remove $venv/.o2o-requirements and rerun)"
mj_dir=$cache/mujoco-3.17.0/lib
mkdir -p "$mj_dir"
ln -sfn "$mj_lib" "$mj_dir/libmujoco.so.3.17.0"
ln -sfn libmujoco.so.3.17.0 "$mj_dir/libmujoco.so"
gym_assets=$site/gymnasium/envs/mujoco/assets
for xml in hopper.xml half_cheetah.xml walker2d_v5.xml; do
  [ -f "$gym_assets/$xml" ] || die "$gym_assets/$xml missing: the venv's gymnasium==1.4.0 is not installed"
done

rpaths="\"-C\", \"link-arg=-Wl,-rpath,$mj_dir\""

# ---- 3. libtorch ---------------------------------------------------------------------
# Pinned wheels: name==version sha256 file
wheels=(
  "torch==2.13.0 60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7 torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl"
  "nvidia-cuda-runtime==13.0.96 7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548 nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl"
  "nvidia-cuda-cupti==13.0.85 4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8 nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_x86_64.whl"
)
wheel_dir=$cache/wheels
torch_sha=$(echo "${wheels[0]}" | cut -d' ' -f2)
tree=$cache/libtorch-2.13.0-cpu-${torch_sha:0:12}

fetch_wheels() {
  mkdir -p "$wheel_dir"
  local req=$wheel_dir/requirements.txt missing=0
  : >"$req"
  for w in "${wheels[@]}"; do
    set -- $w
    echo "$1 --hash=sha256:$2" >>"$req"
    if [ ! -f "$wheel_dir/$3" ] || [ "$(sha256sum "$wheel_dir/$3" | cut -d' ' -f1)" != "$2" ]; then
      rm -f "$wheel_dir/$3"; missing=1
    fi
  done
  if [ $missing -eq 1 ]; then
    log "downloading the torch 2.13.0 and CUDA runtime wheels (~540 MB) into $wheel_dir"
    "$py" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64 \
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      --require-hashes -r "$req" -d "$wheel_dir"
  fi
  for w in "${wheels[@]}"; do
    set -- $w
    [ "$(sha256sum "$wheel_dir/$3" | cut -d' ' -f1)" = "$2" ] || die "sha256 mismatch for $wheel_dir/$3"
  done
}

build_tree() {
  local tmp=$tree.tmp.$$
  rm -rf "$tmp"; mkdir -p "$tmp/lib"
  log "extracting libtorch into $tree"
  "$py" - "$wheel_dir" "$tmp" <<'PY'
import sys, zipfile, os, shutil
wheel_dir, out = sys.argv[1], sys.argv[2]
def take(whl, member, dest):
    with zipfile.ZipFile(os.path.join(wheel_dir, whl)) as z:
        with z.open(member) as src, open(dest, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
torch = "torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl"
with zipfile.ZipFile(os.path.join(wheel_dir, torch)) as z:
    for name in z.namelist():
        if name.startswith("torch/include/") and not name.endswith("/"):
            dest = os.path.join(out, "include", name[len("torch/include/"):])
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            with z.open(name) as src, open(dest, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
for lib in ("libtorch_cpu.so", "libc10.so", "libgomp.so.1"):
    take(torch, "torch/lib/" + lib, os.path.join(out, "lib", lib))
take("nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl",
     "nvidia/cu13/lib/libcudart.so.13", os.path.join(out, "lib", "libcudart.so.13"))
take("nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_x86_64.whl",
     "nvidia/cu13/lib/libcupti.so.13", os.path.join(out, "lib", "libcupti.so.13"))
PY
  strip --strip-unneeded "$tmp/lib/libtorch_cpu.so" "$tmp/lib/libc10.so"
  # torch-sys always links -ltorch; the wheel's libtorch.so pulls in libtorch_cuda, so an
  # empty stand-in with the same soname takes its place (toolchain-facts.md).
  echo '' | c++ -x c++ -shared -fPIC -Wl,-soname,libtorch.so -o "$tmp/lib/libtorch.so" -
  echo "2.13.0" >"$tmp/build-version"
  touch "$tmp/.complete"
  rm -rf "$tree"; mv "$tmp" "$tree"
}

if [ "${LIBTORCH_USE_PYTORCH:-0}" = 1 ]; then
  log "LIBTORCH_USE_PYTORCH=1: using the libtorch of the active Python's torch"
  libtorch_lines=""
else
  if [ ! -f "$tree/.complete" ]; then
    fetch_wheels
    build_tree
  fi
  ln -sfn "$tree" "$repo/.libtorch"
  libtorch_lines="LIBTORCH = \"$tree\"
"
  rpaths="\"-C\", \"link-arg=-Wl,-rpath,$tree/lib\", $rpaths"
fi
rpath_lines="[target.x86_64-unknown-linux-gnu]
rustflags = [$rpaths]
"
# Doctests take rustdocflags, not rustflags.
rustdoc_lines="rustdocflags = [$rpaths]
"

# ---- 4. generated cargo config -------------------------------------------------------
mkdir -p "$repo/.cargo"
new=$(cat <<CFG
# Generated by scripts/bootstrap.sh; not committed. Run \`make bootstrap\` to refresh.
[build]
target-dir = "$target"
${rustdoc_lines:-}
[env]
O2O_AUDIT_PYTHON = "$py"
O2O_AUDIT_GYM_ASSETS = "$gym_assets"
MUJOCO_DYNAMIC_LINK_DIR = "$mj_dir"
${libtorch_lines}
${rpath_lines:-}
CFG
)
if [ ! -f "$repo/.cargo/config.toml" ] || [ "$(cat "$repo/.cargo/config.toml")" != "$new" ]; then
  printf '%s\n' "$new" >"$repo/.cargo/config.toml"
  log "wrote $repo/.cargo/config.toml"
fi
log "ready (cache $cache)"
