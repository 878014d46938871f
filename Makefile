# o2o-audit: the README's two commands are `make demo` and `make test`.
# Both bootstrap what is missing (scripts/bootstrap.sh) and are safe to rerun.

SHELL := /bin/bash
.DEFAULT_GOAL := help

# Large downloads, the libtorch tree and the build live in one user cache shared by all
# clones, CI reruns and `cargo install --path .`.
O2O_AUDIT_CACHE ?= $(or $(XDG_CACHE_HOME),$(HOME)/.cache)/o2o-audit
export O2O_AUDIT_CACHE
CARGO_TARGET_DIR ?= $(O2O_AUDIT_CACHE)/target
export CARGO_TARGET_DIR
# The workspace's crates rebuild incrementally under make (make test after an edit); a
# cold `cargo install` or plain `cargo build` does not pay for it (Cargo.toml,
# [profile.release]).
CARGO_INCREMENTAL ?= 1
export CARGO_INCREMENTAL

DEMO_DIR ?= demo-out
RESULTS_DIR ?= results
JOBS ?= 2
BIN := $(CARGO_TARGET_DIR)/release/o2o-audit
# The scan-only build (no libtorch): copied out of release/, where the next default build
# puts the full binary back.
LEAN_BIN := $(CARGO_TARGET_DIR)/lean/o2o-audit
LEAN_FEATURES := --no-default-features --features mujoco

.PHONY: help bootstrap bootstrap-lean build build-lean wheel wheel-test test demo reproduce clean-demo fuzz

help:
	@echo "make demo       the built-in FrozenLake benchmark (minutes; report in $(DEMO_DIR)/report/)"
	@echo "make reproduce  the paper's FrozenLake experiment (about 15 min on 2 cores; reports/frozenlake-paper/)"
	@echo "make test   build and run every test (release profile)"
	@echo "make build  build the o2o-audit binary into $(BIN)"
	@echo "make build-lean  the scan-only build (no libtorch, no Python) into $(LEAN_BIN)"
	@echo "make wheel  the pip wheel of the scan build into target/wheels/ (installs a pinned maturin)"
	@echo "make fuzz   fuzz every reader for FUZZ_S seconds each (nightly + cargo-fuzz; fuzz/README.md)"

bootstrap:
	@scripts/bootstrap.sh

build: bootstrap
	cargo build --release --locked

# What the scan-only build needs without Python: libmujoco and the MJCF assets unpacked
# from their wheels (scripts/bootstrap-lean.sh). `make bootstrap` covers it too.
bootstrap-lean:
	@scripts/bootstrap-lean.sh

build-lean: bootstrap-lean
	cargo build --release --locked $(LEAN_FEATURES)
	@mkdir -p $(dir $(LEAN_BIN)) && cp $(CARGO_TARGET_DIR)/release/o2o-audit $(LEAN_BIN)

# One profile (release) for tests, demo and `cargo run --release`: torch-sys's C++ and
# the Arrow/Parquet crates compile once.
# `pip install o2o-audit`: the scan build with MuJoCo as a maturin `bindings = "bin"`
# wheel with the o2o_audit module (pyproject.toml, python/). It depends on the `mujoco`
# and `gymnasium` wheels: the binary finds libmujoco.so.3.17.0 in the mujoco package of
# its own environment (PREFIX/bin/o2o-audit, PREFIX/lib/python3.N/{site,dist}-packages/
# mujoco, through the rpath entries below, for the Pythons mujoco 3.17.0 has wheels for),
# and the MJCF files in gymnasium's (o2o_envs::assets). `--auditwheel warn`: libmujoco is
# a dependency's library, not bundled. Its own target folder, since its RUSTFLAGS differ.
# maturin: MATURIN=/path/to/maturin to use your own; otherwise the pinned one that
# scripts/bootstrap-maturin.sh installs into a venv of the user cache on first use.
MATURIN ?=
WHEEL_RPATH := $(foreach n,10 11 12 13 14,$(foreach p,site-packages dist-packages,-C link-arg=-Wl,-rpath,$$ORIGIN/../lib/python3.$(n)/$(p)/mujoco))
wheel: bootstrap-lean
	@m="$(MATURIN)"; [ -n "$$m" ] || m=$$(scripts/bootstrap-maturin.sh) || exit 2; \
	  echo "$$m build --release --locked --auditwheel warn --out target/wheels"; \
	  RUSTFLAGS='$(WHEEL_RPATH)' CARGO_TARGET_DIR='$(CARGO_TARGET_DIR)/wheel' \
	  "$$m" build --release --locked --auditwheel warn --out target/wheels

wheel-test: wheel
	scripts/wheel-test.sh

# The scan-only build is built first (its binary copied out of release/), then every test
# of the default build, then the scan-only binary's smoke test against the full one
# (scripts/lean-smoke.sh: scan.json byte-identical, D4RL and Minari read directly, codecs,
# `report` on tests/fixtures/report/ identical to the full build's).
test: bootstrap
	cargo build --release --locked $(LEAN_FEATURES)
	@mkdir -p $(dir $(LEAN_BIN)) && cp $(CARGO_TARGET_DIR)/release/o2o-audit $(LEAN_BIN)
	cargo test --release --locked --workspace
	cargo build --release --locked
	scripts/lean-smoke.sh $(LEAN_BIN) $(BIN)

# The built-in FrozenLake benchmark (benches/demo.toml): clean and O2OP x no defense and
# env-replay, the paper's networks with 20 offline and 15 online epochs, 4 seeds. Ends with
# the summary table and the path of report.html. A rerun reuses the finished cells.
demo: build
	@start=$$(date +%s); $(BIN) demo -o $(DEMO_DIR) --jobs $(JOBS); code=$$?; \
	echo "make demo: $$(( $$(date +%s) - start )) s wall (exit $$code); CPU user and system time of this shell, then of the demo and its jobs (bash times):"; \
	times; exit $$code

# The paper's FrozenLake experiment (section 5.1) at the paper preset, 5 seeds (807 s wall
# on 2 Zen cores: reports/frozenlake-paper/runs.log). Results in
# $(RESULTS_DIR)/frozenlake-paper (resumable: rerun to continue), the report in
# reports/frozenlake-paper/.
reproduce: build
	@mkdir -p reports/frozenlake-paper
	@start=$$(date +%s); \
	$(BIN) bench benches/frozenlake-paper.toml -o $(RESULTS_DIR)/frozenlake-paper --jobs $(JOBS) \
	  --resume --report reports/frozenlake-paper; code=$$?; \
	wall=$$(( $$(date +%s) - start )); \
	echo "$$(date -u +%FT%TZ) $$($(BIN) --version) on $$(nproc) cores: make reproduce JOBS=$(JOBS) ran $$wall s (exit $$code)" \
	  >> reports/frozenlake-paper/runs.log; \
	echo "make reproduce: $$wall s wall (exit $$code)"; exit $$code

# Coverage-guided fuzzing of every reader (fuzz/README.md): each target for FUZZ_S seconds,
# from its committed corpus (fuzz/corpus/T, read only); new inputs go to fuzz/work/T, and a
# crash, hang (> 1 s) or allocation past the limits to fuzz/artifacts/T and fails the run.
# Not in CI (it needs nightly); `make test` replays the corpus and the artifacts on stable.
FUZZ_S ?= 60
FUZZ_TARGETS ?= parquet truth d4rl minari npz npy bench config
# -detect_leaks=0: LeakSanitizer needs ptrace, which sandboxes block (it then hangs at
# exit); a leak is not a safety bug in Rust. The readers write their input to a temp file:
# TMPDIR=/dev/shm keeps that off the disk.
FUZZ_FLAGS ?= -timeout=1 -rss_limit_mb=2048 -malloc_limit_mb=1024 -max_len=262144 -detect_leaks=0
FUZZ_TARGET_DIR ?= $(CARGO_TARGET_DIR)/fuzz
# The TOML loaders' targets live in their own cargo-fuzz project, fuzz/toml/ (they link
# libtorch and polars); corpora, work and artifacts of every target are under fuzz/.
FUZZ_TOML_TARGETS = bench config
fuzz:
	@command -v cargo-fuzz >/dev/null || { echo "make fuzz needs cargo-fuzz: cargo +nightly install cargo-fuzz"; exit 2; }
	cd fuzz && for t in $(FUZZ_TARGETS); do \
	  case " $(FUZZ_TOML_TARGETS) " in *" $$t "*) d=toml;; *) d=.;; esac; \
	  mkdir -p work/$$t artifacts/$$t && \
	  TMPDIR=$${TMPDIR:-$$( [ -d /dev/shm ] && echo /dev/shm || echo /tmp )} \
	  cargo +nightly fuzz run --fuzz-dir $$d -O -a --target-dir $(FUZZ_TARGET_DIR) $$t \
	    $(CURDIR)/fuzz/work/$$t $(CURDIR)/fuzz/corpus/$$t -- \
	    -max_total_time=$(FUZZ_S) $(FUZZ_FLAGS) -artifact_prefix=$(CURDIR)/fuzz/artifacts/$$t/ -print_final_stats=1 \
	    || exit 1; \
	done

clean-demo:
	rm -rf $(DEMO_DIR)
