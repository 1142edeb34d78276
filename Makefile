# visdyn: the two commands are `make demo` and `make test` (README).
# Every target sets itself up (scripts/setup.sh) and runs in scripts/env.sh.
SHELL := /bin/bash
ENV := source scripts/env.sh &&

.PHONY: evaluate demo test setup build gen-msgs golden fmt lint help bench-sim bench-inference bench-latency expert-eval pictures bags bench-bags bench-demo

help:
	@echo "make demo      headless demo of what exists (see README)"
	@echo "make test      the whole test suite (what CI runs)"
	@echo "make setup     venv (exact pins) + Rust build"
	@echo "make gen-msgs  regenerate Rust/Python types from the .msg files"
	@echo "make golden    regenerate the golden CDR files from Cyclone DDS"
	@echo "make fmt       format Rust and Python"
	@echo "make bench-sim the simulator benchmark (bench/results/sim.json)"
	@echo "make bench-inference  policy + dynamics and DINOv2 in Rust vs PyTorch (bench/results/inference.json)"
	@echo "make bench-latency  transport (with and without the view), every learned variant real time vs lockstep (bench/results/latency.json)"
	@echo "make expert-eval  the scripted expert on 100 seeds x presets (docs/sim.md)"
	@echo "make evaluate  variants x condition presets -> results/eval (table, CSV, plots); EPISODES=100, ARGS=--reuse"
	@echo "make pictures  course overviews and onboard strips per preset (docs/img)"
	@echo "make train-phase1 CONFIG=train/configs/phase1_reduced.toml [NAME=...] [ARGS=...]  phase 1: DAgger and/or PPO, as the config says (docs/training.md)"
	@echo "make bench-ppo  phase-1 PPO steps/s vs the raw env and SB3 (bench/results/ppo.json)"
	@echo "make encoder-data  record the encoder's frame datasets once (runs/encoder/frames_*)"
	@echo "make encoder   pretrain the ViT encoder (DINO + iBOT; train/configs/encoder_dino.toml) [ARGS=--resume runs/encoder_dino]"
	@echo "make probes    linear probes of the encoders per preset (results/encoder/probes.json)"
	@echo "make observability  what the camera sees of projectiles, per camera variant (results/anticipation/observability.json)"
	@echo "make bags      re-record the small test/demo bags in bags/ (lockstep graph + recorder_node)"
	@echo "make bench-demo  wall time of 'make demo' (set-up warm) vs a 180 s budget, x3 (bench/results/demo.json)"
	@echo "make bench-bags  recorder drops at 224x224/30 Hz, writer and reader MB/s vs rosbags, player jitter (bench/results/bags.json)"

demo:
	@scripts/demo.sh

test:
	@scripts/test.sh

setup:
	@scripts/setup.sh

build: setup
	@$(ENV) cargo build --workspace --bins --locked

gen-msgs: setup
	@$(ENV) python msgs/codegen/gen_msgs.py

golden: setup
	@$(ENV) python msgs/tests/golden/generate.py

fmt: setup
	@$(ENV) cargo fmt --all && ruff format .

lint: setup
	@$(ENV) cargo fmt --all --check && ruff check . && ruff format --check . && \
	  cargo clippy --workspace --all-targets --locked -- -D warnings

bench-demo: setup
	@$(ENV) python bench/bench_demo.py

bench-sim: setup
	@$(ENV) python bench/bench_sim.py

expert-eval: setup
	@$(ENV) python bench/expert_eval.py

pictures: setup
	@$(ENV) python scripts/render_conditions.py

bench-inference: setup
	@$(ENV) python bench/bench_inference.py

bench-latency: setup
	@$(ENV) scripts/isolated.sh python bench/bench_latency.py $(ARGS)

EPISODES ?= 100
evaluate: setup
	@$(ENV) cargo build --release --locked -p visdyn-train --bin train && \
	  VISDYN_TRAIN_BIN="$$CARGO_TARGET_DIR/release/train" \
	  python -m visdyn_bridge.evaluation --episodes $(EPISODES) --out results/eval $(ARGS)

bags: setup
	@$(ENV) cargo build --locked -p visdyn_bag_tools -p visdyn-bags -p visdyn_nodes --bins && \
	  scripts/isolated.sh python scripts/record_bags.py

bench-bags: setup
	@$(ENV) cargo build --locked --release -p visdyn_bag_tools -p visdyn-bags --bins && \
	  scripts/isolated.sh python bench/bench_bags.py

.PHONY: train-phase1 bench-ppo
CONFIG ?= train/configs/phase1_reduced.toml
train-phase1: setup
	@$(ENV) cargo build --release --locked -p visdyn-train --bin train && \
	  "$$CARGO_TARGET_DIR/release/train" phase1 --config $(CONFIG) $(if $(NAME),--name $(NAME)) $(ARGS)

bench-ppo: setup
	@$(ENV) python bench/bench_ppo.py

# Issue 27, item 1: projectile pixels against distance, and what a hit shows
# before its impact, per camera resolution / field of view and history length.
.PHONY: observability
observability: setup
	@$(ENV) python bench/observability.py $(ARGS)

# Issue 27, items 2 and 4: anticipation heads on the shipped vision agent's
# module, scored against ballistic extrapolation (results/anticipation/).
.PHONY: bench-anticipation
bench-anticipation: setup
	@$(ENV) python bench/bench_anticipation.py $(ARGS)

# The vision encoder in DINOv2's place (docs/training.md, "The frozen encoder").
.PHONY: encoder-data encoder probes
encoder-data: setup
	@$(ENV) python -m visdyn_bridge.frames --out runs/encoder/frames_pretrain --block encoder_pretrain --episodes 300 --every 3 && \
	  python -m visdyn_bridge.frames --out runs/encoder/frames_probe --block encoder_probe --probe --train-episodes 60 --episodes 24 --every 3

encoder: setup
	@$(ENV) cargo build --release --locked -p visdyn-train --bin train && \
	  "$$CARGO_TARGET_DIR/release/train" encoder $(if $(ARGS),$(ARGS),--config train/configs/encoder_dino.toml)

probes: setup
	@$(ENV) cargo build --release --locked -p visdyn-train --bin train && \
	  "$$CARGO_TARGET_DIR/release/train" probe --frames runs/encoder/frames_probe \
	    --encoder vit_dino=models/shipped/encoder/encoder \
	    --encoder patch_shipped=models/shipped/vision/encoder \
	    --encoder vit_random=random:models/shipped/encoder/encoder \
	    --out results/encoder/probes.json
