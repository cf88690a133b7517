# Two entry points that work on a fresh clone: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all lint bench model baselines evaluate clean foxglove-schemas browser

$(STAMP): pyproject.toml setup.py twin/stream/_kalman.c twin/operator/_resmlp.c
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: this picks the CPU build; an unpinned torch pulls a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/twin demo

# Foxglove's official JSON schemas (npm @foxglove/schemas, pinned) for the viewer-channel tests,
# fetched once into build/; without npm or the network those tests skip and say why.
foxglove-schemas: setup
	-@$(PY) tests/adapters/_foxglove_official.py

# A headless browser for the rendered-report test (tests/cli/test_report_cli.py): Debian's
# chromium, installed where the machine runs as root with apt; elsewhere that test skips.
browser:
	-@if ! command -v chromium >/dev/null && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		(apt-get update -qq && apt-get install -y -qq chromium >/dev/null) \
		|| echo "note: chromium could not be installed; the rendered-report test will skip" >&2; \
	fi

test: setup foxglove-schemas browser
	@$(VENV)/bin/ruff check .
	@$(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: the set-up is broken" >&2; fi; \
	exit $$rc

test-all: setup foxglove-schemas browser
	$(PY) -m pytest -q -m ''

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: setup
	$(PY) bench/run_all.py

# The shipped default model, reproduced from scratch, bit for bit: the schedule runs over a fixed
# number of epochs (not the clock), so the same command with the same thread count writes the
# same weights on any machine, busy or not (tests/cli/test_train_cli.py checks it on a tiny run).
GENERATE = mkdir -p build && $(VENV)/bin/twin dataset generate

build/train.npz: | setup
	$(GENERATE) --n 5000 --rotations paper --seed 0 -o $@

build/train10k.npz: | setup
	$(GENERATE) --n 10000 --rotations paper --seed 2 -o $@

build/test.npz: | setup
	$(GENERATE) --n 1000 --rotations none --seed 1 -o $@

# Stage 2 starts from stage 1's weights and trains on 40,000 fresh unrotated box ICs joined with
# 3000 ICs x 8 rotations, so that the box is learnt finer and the rotated ICs are kept.
build/box40k.npz: | setup
	$(GENERATE) --n 40000 --rotations none --seed 3 -o $@

build/rot3k.npz: | setup
	$(GENERATE) --n 3000 --rotations paper --seed 4 -o $@

build/stage1.twin: build/train10k.npz
	$(VENV)/bin/twin train build/train10k.npz -o $@ --arch resmlp \
		--width 192 --epochs 1100 --threads 2 --seed 0 --model-id twin-resmlp-4x192-v2

build/stage2.twin: build/stage1.twin build/box40k.npz build/rot3k.npz
	$(VENV)/bin/twin train build/box40k.npz build/rot3k.npz --init build/stage1.twin \
		-o $@ --epochs 500 --lr 2e-4 --lr-final 1e-6 --threads 2 \
		--seed 0 --model-id twin-resmlp-4x192-v4

# Stage 3, the box expert: stage 2 trained on the box ICs alone, which it then answers for
# (inside the paper's training box in every component); stage 2 answers for the rest.
build/expert.twin: build/stage2.twin build/box40k.npz
	$(VENV)/bin/twin train build/box40k.npz --init build/stage2.twin -o $@ --epochs 150 \
		--lr 1e-4 --lr-final 1e-6 --threads 2 --seed 0 --model-id twin-resmlp-4x192-v5-box

model: build/stage2.twin build/expert.twin
	$(VENV)/bin/twin model combine build/stage2.twin --expert build/expert.twin --box paper \
		-o twin/models/default.twin --model-id twin-resmlp-4x192-v5

# The paper's shapes, trained on the same data with a 10-minute budget each on one thread
# (they were trained side by side, one core each).
baselines: build/train.npz
	$(VENV)/bin/twin train build/train.npz -o twin/models/paper-fcnn.twin --arch fcnn --threads 1 \
		--time-budget 600 --seed 0
	$(VENV)/bin/twin train build/train.npz -o twin/models/paper-gru.twin --arch gru --threads 1 \
		--time-budget 600 --seed 0

# Table I, error vs radius, rotation test and IC families for the shipped models.
evaluate: build/test.npz
	$(VENV)/bin/twin evaluate twin/models/default.twin twin/models/paper-fcnn.twin \
		twin/models/paper-gru.twin --test build/test.npz -o evaluation

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache twin/stream/_kalman.*.so twin/operator/_resmlp.*.so
