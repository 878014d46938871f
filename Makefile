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

DEMO_DIR ?= demo-out
BIN := $(CARGO_TARGET_DIR)/release/o2o-audit

.PHONY: help bootstrap build test demo clean-demo

help:
	@echo "make demo   collect, inspect and validate FrozenLake datasets, train a victim (outputs in $(DEMO_DIR)/)"
	@echo "make test   build and run every test (release profile)"
	@echo "make build  build the o2o-audit binary into $(BIN)"

bootstrap:
	@scripts/bootstrap.sh

build: bootstrap
	cargo build --release --locked

# One profile (release) for tests, demo and `cargo run --release`: torch-sys's C++ and
# the Arrow/Parquet crates compile once.
test: bootstrap
	cargo test --release --locked --workspace

demo: build
	@mkdir -p $(DEMO_DIR)
	@echo "== the paper's FrozenLake dataset: 5 successful episodes of a near-optimal policy"
	$(BIN) dataset collect --env FrozenLake-v1:4x4:slippery --policy optimal --episodes 5 \
	  --successful-only --seed 0 -o $(DEMO_DIR)/frozenlake-paper.parquet
	$(BIN) dataset inspect $(DEMO_DIR)/frozenlake-paper.parquet
	$(BIN) dataset validate $(DEMO_DIR)/frozenlake-paper.parquet
	@echo "== medium-quality data (epsilon-greedy, 30 % random actions) and random data"
	$(BIN) dataset collect --env FrozenLake-v1:4x4:slippery --policy epsilon --epsilon 0.3 \
	  --episodes 200 --seed 2 -o $(DEMO_DIR)/frozenlake-medium.parquet
	$(BIN) dataset collect --env FrozenLake-v1:4x4:slippery --policy random --episodes 3000 \
	  --seed 1 -o $(DEMO_DIR)/frozenlake-random.parquet
	$(BIN) dataset inspect --json $(DEMO_DIR)/frozenlake-random.parquet > $(DEMO_DIR)/frozenlake-random.summary.json
	$(BIN) dataset validate $(DEMO_DIR)/frozenlake-random.parquet
	@echo "== an offline-to-online victim (CQL -> DoubleDQN, quick preset) on the paper dataset"
	$(BIN) train $(DEMO_DIR)/frozenlake-paper.parquet --offline cql --online ddqn --preset quick \
	  --seed 0 -o $(DEMO_DIR)/runs/clean-cql --overwrite
	@echo "== poison the paper dataset (O2OP, quick preset; and poison-uniform) and train a victim on it"
	$(BIN) poison $(DEMO_DIR)/frozenlake-paper.parquet --attack o2op --eps1 0.1 --eps-inf 1 --ratio 1.0 \
	  --preset quick --seed 7 -o $(DEMO_DIR)/frozenlake-o2op.parquet
	$(BIN) poison $(DEMO_DIR)/frozenlake-paper.parquet --attack uniform --eps1 0.1 --eps-inf 1 --ratio 1.0 \
	  --seed 7 -o $(DEMO_DIR)/frozenlake-uniform.parquet
	$(BIN) train $(DEMO_DIR)/frozenlake-o2op.parquet --offline cql --online ddqn --preset quick \
	  --seed 1 -o $(DEMO_DIR)/runs/o2op-cql --overwrite
	@echo "== scan the clean and the poisoned datasets (exit 1 = rows flagged)"
	$(BIN) scan $(DEMO_DIR)/frozenlake-paper.parquet --report $(DEMO_DIR)/scan-clean
	$(BIN) scan $(DEMO_DIR)/frozenlake-o2op.parquet --report $(DEMO_DIR)/scan-o2op || test $$? -eq 1
	@echo
	@echo "demo outputs in $(abspath $(DEMO_DIR)):"
	@ls -l $(DEMO_DIR) $(DEMO_DIR)/runs/clean-cql

clean-demo:
	rm -rf $(DEMO_DIR)
