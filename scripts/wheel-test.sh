#!/usr/bin/env bash
# `make wheel-test`: installs the wheel of `make wheel` (target/wheels/) with its
# dependencies (mujoco, gymnasium; from the user cache's wheels folder where `make
# bootstrap` put them, else from PyPI) into a fresh venv, and scans and validates a
# D4RL-layout Hopper file from Python and from the installed binary, MuJoCo replay included.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
whl=$(ls -t "$repo"/target/wheels/o2o_audit-*.whl 2>/dev/null | head -1)
[ -n "$whl" ] || { echo "wheel-test: no wheel in target/wheels (run make wheel)" >&2; exit 1; }
work=$(mktemp -d "${TMPDIR:-/tmp}/o2o-wheel-test.XXXXXX")
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/v"
cache=${O2O_AUDIT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/o2o-audit}
"$work/v/bin/pip" install --quiet --find-links "$cache/wheels" "$whl"
version=$("$work/v/bin/o2o-audit" --version)
[[ $version == *"scan-only build"*"MuJoCo 3.17.0"* ]] || { echo "wheel-test: not the scan build with MuJoCo: $version" >&2; exit 1; }
h5=$repo/tests/fixtures/hostile/control/hopper-medium-v2.hdf5
# The binary alone (no help from the Python module's environment): libmujoco through its
# rpath, the MJCF files from the venv's gymnasium.
(cd "$work" && env -u O2O_AUDIT_GYM_ASSETS -u LD_LIBRARY_PATH "$work/v/bin/o2o-audit" scan "$h5" --json --no-limit > alone.json) || [ $? -eq 1 ]
"$work/v/bin/python" - "$work/alone.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
replay = next(d for d in r["detectors"] if d["detector"] == "replay")
assert replay["skipped"] is None and replay["details"]["replayed"] == r["rows"], replay
PY
(cd "$work" && "$work/v/bin/python" - "$h5" <<'PY'
import sys
import o2o_audit
path = sys.argv[1]
r = o2o_audit.scan(path, no_limit=True)
assert r["verdict"] in ("clean", "flagged"), r["verdict"]
assert r["format"] == "d4rl" and r["env"] == "hopper-medium-v2", (r["format"], r["env"])
replay = next(d for d in r["detectors"] if d["detector"] == "replay")
assert replay["skipped"] is None, replay
assert replay["details"]["replayed"] == r["rows"], replay["details"]
assert "MuJoCo 3.17.0" in replay["details"]["model"], replay["details"]
v = o2o_audit.validate(path)
assert v["valid"] is True, v
try:
    o2o_audit.scan("missing.hdf5")
    raise SystemExit("no error on a missing file")
except o2o_audit.O2oAuditError as e:
    assert e.code == 2 and "missing.hdf5" in str(e), e
print(f"wheel-test: ok: {r['rows']} rows, verdict {r['verdict']}, replay: {replay['details']['replayed']} rows through {replay['details']['model']}")
PY
)
