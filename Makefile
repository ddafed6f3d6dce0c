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
# free space make install needs for .venv (about 1.8 GiB installed, pip's temporary files on top)
INSTALL_NEEDS_MIB ?= 3072

.PHONY: install warm demo paper test test-fast lint bench clean schema install-check

LOCKS := requirements/runtime.lock requirements/extras.lock requirements/dev.lock

$(STAMP): pyproject.toml $(LOCKS)
	bash scripts/check_disk.sh $(INSTALL_NEEDS_MIB)
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: its CPU build lies on this disk; anything looser pulls a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	# the lock in three parts: what percopt needs to run, the optional extras, the suite and lint
	$(BIN)/python -m pip install -q $(addprefix -r ,$(LOCKS))
	$(BIN)/python -m pip install -q --no-deps -e .
	# numba compiles the renderer's kernels once per machine (cached beside the modules): now,
	# as a step of its own, not inside the first command's timings
	$(BIN)/python -m percopt_cli.imaging.warm
	touch $(STAMP)

install: $(STAMP)

# after editing a kernel module: compile again now rather than in the next command
warm: $(STAMP)
	$(BIN)/python -m percopt_cli.imaging.warm

demo: $(STAMP)
	bash scripts/demo.sh $(DEMO)

paper: $(STAMP)
	PERCOPT=$(BIN)/percopt bash scripts/paper.sh $(PAPER_OUT) $(PAPER_N) $(PAPER_BUDGET)

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile tests

# the fast lane (under 2 minutes on 2 cores): no subprocess kills, cold compiles or packaging builds
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile -m "not slow" tests

# The documented install without the Makefile, from nothing, into a throw-away venv (minutes).
# The wheel is built first and installed as a pip user installs it (its configs are package data).
install-check:
	rm -rf build/install-check build/wheel && $(PY) -m venv build/install-check
	build/install-check/bin/python -m pip install -q torch==2.13.0
	build/install-check/bin/python -m pip wheel -q --no-deps -w build/wheel .
	build/install-check/bin/python -m pip install -q "$$(ls build/wheel/percopt-*.whl)[dask,pandas]"
	cd build && install-check/bin/percopt --version && install-check/bin/percopt config show ../configs/roundabout.yaml > /dev/null
	cd build && install-check/bin/python -c "import percopt_cli as pc; cfg = pc.load_config('paper'); print('install-check: paper config', cfg.name, 'from', pc.__file__)"
	cd build && rm -rf install-check-init && install-check/bin/percopt config init certified install-check-init > /dev/null && install-check/bin/percopt config show install-check-init/certified.yaml > /dev/null
	cd build && install-check/bin/python -c "import percopt_cli as pc; r = pc.simulate(pc.load_config(None, ['simulation.horizon=5'])); print('install-check: ok', r.perception.samples, 'samples')"

schema: $(STAMP)
	$(BIN)/percopt config schema > configs/schema.json
	$(BIN)/percopt config schema --sweep > configs/sweep-schema.json

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(DEMO) $(PAPER_OUT) build *.egg-info
