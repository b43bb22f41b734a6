# Two commands on a fresh machine: `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
PIP     := $(VPY) -m pip
STAMP   := $(VENV)/.installed
TSTAMP  := $(VENV)/.installed-test

.PHONY: demo test install clean nets bench models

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

# Retrain the shipped policy with the project's own commands, measure it on held-out
# seeds and ship it with its model card (about an hour on 2 cores).
POLICY_RUN := runs/models/policy
POLICY_CMD := charsim train policy --config charsim/models/policy.train.yaml --out $(POLICY_RUN)
models: $(STAMP)
	rm -rf $(POLICY_RUN)
	$(VENV)/bin/$(POLICY_CMD)
	$(VENV)/bin/charsim eval policy --model $(POLICY_RUN)/policy.zip --out $(POLICY_RUN)/eval.json
	$(VPY) -m charsim.policy.card $(POLICY_RUN) charsim/models "$(POLICY_CMD)"

bench: $(STAMP)
	$(VPY) benchmarks/bench_world.py

clean:
	rm -rf $(VENV) build *.egg-info runs .pytest_cache
