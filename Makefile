# percopt: `make demo` and `make test` do all the set-up on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO := demo-out
# make paper: the paper's Sec. 5 (configs/paper.yaml) into $(PAPER_OUT); quick variant for a
# try: make paper PAPER_N=2000 PAPER_BUDGET=30s
PAPER_OUT ?= paper-out
PAPER_N ?= 94500
PAPER_BUDGET ?= 5m

.PHONY: install demo paper test lint bench clean

$(STAMP): pyproject.toml requirements.lock
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: its CPU build lies on this disk; anything looser pulls a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -r requirements.lock
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	bash scripts/demo.sh $(DEMO)

paper: $(STAMP)
	PERCOPT=$(BIN)/percopt bash scripts/paper.sh $(PAPER_OUT) $(PAPER_N) $(PAPER_BUDGET)

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile tests

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(DEMO) $(PAPER_OUT) build *.egg-info
