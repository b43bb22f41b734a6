# Two commands on a fresh machine: `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
PIP     := $(VPY) -m pip
STAMP   := $(VENV)/.installed
TSTAMP  := $(VENV)/.installed-test

.PHONY: demo test install clean nets bench

$(VPY):
	$(PY) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml | $(VPY)
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e .
	touch $@

$(TSTAMP): $(STAMP)
	$(PIP) install --quiet -e '.[test]'
	touch $@

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/charsim run --out runs/demo --overwrite

test: $(TSTAMP)
	$(VPY) -m pytest -q -m "not slow"

# Rebuild the shipped default network from its plain-XML sources.
nets: $(STAMP)
	$(VENV)/bin/charsim net build --out sumo_nets/roundabout.net.xml

bench: $(STAMP)
	$(VPY) benchmarks/bench_world.py

clean:
	rm -rf $(VENV) build *.egg-info runs .pytest_cache
