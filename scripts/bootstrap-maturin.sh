#!/usr/bin/env bash
# maturin for `make wheel`, in a venv of the user cache ($O2O_AUDIT_CACHE/venv-maturin), so
# that `make wheel` needs nothing installed by hand. Pinned: maturin 1.16.0 (the version
# the wheel was first built and tested with, README "Scan in CI"), by sha256 on x86_64
# Linux (the one wheel PyPI serves there). Prints the maturin binary's path. Safe to rerun.
set -euo pipefail
cache=${O2O_AUDIT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/o2o-audit}
venv=$cache/venv-maturin
version=1.16.0
sha=837db2f4d93d4899c3ac393fb3cc9eebf35b6002336e5d574f4a4fb6c49fe283
log() { printf 'bootstrap-maturin: %s\n' "$*" >&2; }
die() { printf 'bootstrap-maturin: error: %s\n' "$*" >&2; exit 1; }

if [ -x "$venv/bin/maturin" ] && [ "$("$venv/bin/maturin" --version 2>/dev/null)" = "maturin $version" ]; then
  echo "$venv/bin/maturin"
  exit 0
fi
command -v python3 >/dev/null 2>&1 || die "python3 not found (make wheel builds a Python wheel)"
log "installing maturin $version into $venv"
rm -rf "$venv"
python3 -m venv "$venv" || die "python3 -m venv failed (Debian: apt-get install python3-venv)"
req=$(mktemp)
trap 'rm -f "$req"' EXIT
if [ "$(uname -s)-$(uname -m)" = "Linux-x86_64" ]; then
  echo "maturin==$version --hash=sha256:$sha" >"$req"
  "$venv/bin/pip" install --quiet --disable-pip-version-check --only-binary :all: --require-hashes -r "$req" \
    || die "pip install maturin==$version failed (network? see above)"
else
  "$venv/bin/pip" install --quiet --disable-pip-version-check "maturin==$version" \
    || die "pip install maturin==$version failed (network? see above)"
fi
echo "$venv/bin/maturin"
