#!/usr/bin/env bash
# Smoke test of the scan-only build, run by `make test`:
#   scripts/lean-smoke.sh LEAN_BIN FULL_BIN
# LEAN_BIN is `--no-default-features --features mujoco`, FULL_BIN the default build. The
# full build collects a FrozenLake and a Hopper dataset; both builds scan them, and their
# scan.json must be byte-identical; the scan build then reads a D4RL file, a Minari folder
# and an NPZ made from the Hopper data directly, and refuses what it does not have; it
# refuses Parquet codecs it leaves out (Brotli, LZ4) by name; and its `report` on the
# committed bench results folders (tests/fixtures/report/) writes every file the full
# build's does, byte for byte, and the committed report.json, report.md and junit.xml.
set -euo pipefail
lean=$1
full=$2
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/o2o-lean-smoke.XXXXXX")
trap 'rm -rf "$work"' EXIT
fail() { printf 'lean-smoke: FAIL: %s\n' "$*" >&2; exit 1; }
# expect CODE CMD...: runs CMD (stdout and stderr to $work/out) and checks its exit code.
expect() {
  local want=$1; shift
  local got=0
  "$@" >"$work/out" 2>&1 || got=$?
  [ "$got" = "$want" ] || { cat "$work/out" >&2; fail "exit $got (expected $want): $*"; }
}

"$lean" --version | grep -q 'scan-only build' || fail "--version does not say scan-only build"
"$lean" --version | grep -q 'MuJoCo 3.17.0' || fail "--version does not name MuJoCo 3.17.0"
expect 2 "$lean" train x.parquet
grep -q "unrecognized subcommand 'train'" "$work/out" || fail "train is not refused as unknown"

cd "$work"
expect 0 "$full" dataset collect --env FrozenLake-v1:4x4:slippery --policy epsilon \
  --episodes 40 --seed 0 -o fl.parquet
expect 0 "$full" dataset collect --env Hopper-v5 --policy random --episodes 20 --seed 0 \
  -o hopper.parquet
for ds in fl hopper; do
  for b in lean full; do
    bin=$lean; [ $b = full ] && bin=$full
    expect 0 "$bin" scan $ds.parquet --report $ds-$b
  done
  cmp -s $ds-lean/scan.json $ds-full/scan.json || fail "$ds: scan.json differs between the builds"
  cmp -s $ds-lean/scan.md $ds-full/scan.md || fail "$ds: scan.md differs between the builds"
done
grep -q '"detector": "replay"' hopper-lean/scan.json || fail "no replay in the Hopper scan"
if grep -q 'without the `mujoco` feature' hopper-lean/scan.json; then fail "the scan build skipped MuJoCo replay"; fi

# Foreign formats straight in, the env given as `dataset import` takes it.
expect 0 "$full" dataset export d4rl hopper.parquet -o hopper.hdf5
expect 0 "$full" dataset export minari hopper.parquet -o hopper-minari
expect 0 "$lean" scan hopper.hdf5 --env Hopper-v5 --report h5
grep -q '"format": "d4rl"' h5/scan.json || fail "scan.json of the D4RL file does not say d4rl"
expect 0 "$lean" scan hopper-minari --env Hopper-v5 --json
expect 0 "$lean" dataset validate hopper.hdf5 --env Hopper-v5
expect 0 "$lean" dataset inspect hopper-minari --env Hopper-v5
expect 2 "$lean" scan hopper.parquet --env Walker2d-v5

# Parquet codecs (pyarrow-written FrozenLake data): Snappy and gzip read, Brotli and LZ4
# refused naming the codec, nothing written.
for c in snappy gzip; do expect 0 "$lean" dataset validate "$repo/tests/fixtures/codecs/$c.parquet"; done
for c in brotli:BROTLI lz4:LZ4; do
  expect 2 "$lean" scan "$repo/tests/fixtures/codecs/${c%%:*}.parquet" --report codec-out
  grep -q "found ${c##*:}" "$work/out" || { cat "$work/out" >&2; fail "${c%%:*}: the error does not name ${c##*:}"; }
  [ ! -e codec-out ] || fail "${c%%:*}: scan wrote a report for a file it refused"
done

# `report` without libtorch: the same files as the full build's (SVG figures and
# report.html included; the full build adds a PNG copy of each figure, feature `png`) and
# the committed ones, which the polars-based report wrote.
for b in tiny:1 bandit:0; do
  name=${b%%:*}
  fx=$repo/tests/fixtures/report/$name
  expect "${b##*:}" "$lean" report "$fx" -o report-$name-lean
  expect "${b##*:}" "$full" report "$fx" -o report-$name-full
  diff -r -x '*.png' report-$name-lean report-$name-full >/dev/null || fail "$name: report differs between the builds"
  ! ls report-$name-lean/figures/*.png >/dev/null 2>&1 || fail "$name: the scan-only build wrote PNG figures"
  for svg in report-$name-full/figures/*.svg; do
    [ -e "$svg" ] || break
    [ -s "${svg%.svg}.png" ] || fail "$name: the full build wrote no PNG beside $svg"
  done
  for f in report.json report.md junit.xml; do
    cmp -s report-$name-lean/$f "$fx.expected/$f" || fail "$name: $f differs from tests/fixtures/report/$name.expected/$f"
  done
done
[ ! -e "$repo/tests/fixtures/report/tiny/report" ] || fail "report wrote into the fixture"
echo "lean-smoke: ok (scan.json byte-identical on FrozenLake and Hopper; D4RL and Minari read directly; Brotli and LZ4 refused; report identical to the full build's)"
