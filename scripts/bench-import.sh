#!/usr/bin/env bash
# Times the real-dataset path on ROWS Hopper-shaped rows (default 1,000,000, the issue's
# acceptance size): write a D4RL file with h5py and a Minari folder with minari, then
# import, validate, export and read the export back with h5py / minari, each under
# /usr/bin/time -v (wall time and peak RSS). Prints one line per step; not part of
# `make test` (speed figures are measured, never asserted).
#
#   scripts/bench-import.sh [ROWS] [WORKDIR]
set -euo pipefail

rows=${1:-1000000}
repo=$(cd "$(dirname "$0")/.." && pwd)
cache=${O2O_AUDIT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/o2o-audit}
py=${O2O_AUDIT_PYTHON:-$cache/venv-py311/bin/python}
bin=${O2O_AUDIT_BIN:-${CARGO_TARGET_DIR:-$cache/target}/release/o2o-audit}
work=${2:-$(mktemp -d)}
mkdir -p "$work"
[ -x "$bin" ] || { echo "no binary at $bin: run make build (or set O2O_AUDIT_BIN)" >&2; exit 1; }
[ -x /usr/bin/time ] || { echo "/usr/bin/time missing: apt-get install time" >&2; exit 1; }

step() { # name command...
  local name=$1; shift
  /usr/bin/time -v -o "$work/time.txt" "$@" >"$work/out.txt" 2>&1 || { cat "$work/out.txt" >&2; exit 1; }
  local wall rss
  wall=$(sed -n 's/.*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$work/time.txt")
  rss=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$work/time.txt")
  printf '%-28s wall %8s   max RSS %6d MiB\n' "$name" "$wall" $((rss / 1024))
}

echo "rows: $rows   workdir: $work   binary: $bin"
cd "$work"
rm -rf hopper-minari minari-export
step "fixture d4rl (h5py)" "$py" "$repo/scripts/make-d4rl-fixture.py" d4rl hopper-medium-v2.hdf5 --rows "$rows"
step "import d4rl" "$bin" dataset import d4rl hopper-medium-v2.hdf5 -o d4rl.parquet
step "validate" "$bin" dataset validate d4rl.parquet
step "export d4rl" "$bin" dataset export d4rl d4rl.parquet -o d4rl-export.hdf5
step "h5py read-back + compare" "$py" "$repo/scripts/check-roundtrip.py" d4rl hopper-medium-v2.hdf5 d4rl-export.hdf5
step "fixture minari (minari)" "$py" "$repo/scripts/make-d4rl-fixture.py" minari hopper-minari --rows "$rows"
step "import minari" "$bin" dataset import minari hopper-minari -o minari.parquet
step "validate" "$bin" dataset validate minari.parquet
step "export minari" "$bin" dataset export minari minari.parquet -o minari-export
step "minari read-back + compare" "$py" "$repo/scripts/check-roundtrip.py" minari hopper-minari minari-export
ls -l "$work"/*.hdf5 "$work"/*.parquet | awk '{printf "%12d  %s\n", $5, $9}'
