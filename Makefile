# Two commands on a fresh machine: `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
PIP     := $(VPY) -m pip
STAMP   := $(VENV)/.installed
TSTAMP  := $(VENV)/.installed-test

.PHONY: demo test browser check install clean nets bench bench-service serve models models-policy models-policy-remeasure models-iin paper-noise sumo-drivers

$(VPY):
	$(PY) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# torch first and pinned, the CPU build: PyPI's Linux torch (pinned or not) is the multi-GB
# CUDA build, so PyTorch's CPU index is searched too (its 2.13.0+cpu is the version pip
# prefers); where that index cannot be reached, a local wheel (pip's find-links) or PyPI's.
# --no-deps: only torch is looked up there (its dependencies come with the package's).
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
$(STAMP): pyproject.toml | $(VPY)
	$(PIP) install --quiet --no-deps torch==2.13.0 --extra-index-url $(TORCH_INDEX)
	$(PIP) install --quiet -e .
	touch $@

$(TSTAMP): $(STAMP)
	$(PIP) install --quiet -e '.[test]'
	touch $@

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/charsim run --out runs/demo --overwrite

# the whole suite (what CI runs); `make check`: the fast inner loop, without the tests
# marked slow (end-to-end runs with real processes, servers, training; a few minutes)
test: $(TSTAMP) browser
	$(VPY) -m pytest -q

# The web view's tests drive Debian's headless Chromium. Installed here when missing, if
# this runs as root where apt-get is (CI's clean machine); elsewhere those tests skip and
# say how to install it.
browser:
	@if ! command -v chromium > /dev/null || ! command -v chromedriver > /dev/null; then \
	  if command -v apt-get > /dev/null && [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      --no-install-recommends chromium chromium-driver > /dev/null) \
	    || echo "warning: could not install chromium/chromium-driver; the web-view tests will skip" >&2; \
	  fi; \
	fi

check: $(TSTAMP)
	$(VPY) -m pytest -q -m "not slow"

# Rebuild the shipped default network from its spec (charsim net build's defaults), and
# rewrite its plain-XML sources beside it (they are written from the spec, not read).
nets: $(STAMP)
	$(VENV)/bin/charsim net build --out sumo_nets/roundabout.net.xml --sources sumo_nets --overwrite

# Retrain the shipped policy with the project's own commands, measure it on held-out
# seeds and ship it with its model card (about an hour on 2 cores).
POLICY_RUN := runs/models/policy
POLICY_CMD := charsim train policy --config charsim/models/policy.train.yaml --out $(POLICY_RUN)
# validation seeds for choosing among the checkpoints (the card's held-out seeds are others)
SELECT_SEEDS := 2001,2002,2003,2004,2005,2006,2007,2008
models: models-policy models-iin

# the shipped policy measured again on its held-out seeds by today's charsim, beside the
# card's figures from when it shipped (the simulator's code moves; the file does not)
models-policy-remeasure: $(STAMP)
	$(VENV)/bin/charsim eval policy --model charsim/models/policy.zip --out runs/models/policy-remeasure.json --overwrite
	$(VPY) -m charsim.policy.card --remeasure runs/models/policy-remeasure.json charsim/models "charsim eval policy --model charsim/models/policy.zip"

models-policy: $(STAMP)
	rm -rf $(POLICY_RUN)
	$(VENV)/bin/$(POLICY_CMD)
	$(VENV)/bin/charsim eval checkpoints $(POLICY_RUN) --seeds $(SELECT_SEEDS) --min-transitions 500000 --finalists 2 --workers 2
	$(VENV)/bin/charsim eval policy --model $(POLICY_RUN)/policy_selected.zip --out $(POLICY_RUN)/eval.json
	$(VPY) -m charsim.policy.card $(POLICY_RUN) charsim/models "$(POLICY_CMD)"

# Then the IINs on datasets of the shipped policy: training (120 episodes, seed 1) and
# held-out (30 episodes, seed 9001, never used in training); one to two hours on 2 cores
# (the LSTM alone trains for 50–100 min on one core, by the machine's speed that day).
IIN_DATA  := runs/models/data
DATA_OPTS := --density 200,400,600,800 --min-steps 10 --workers 2 --overwrite -q
models-iin: $(STAMP)
	$(VENV)/bin/charsim data generate -n 120 --seed 1 $(DATA_OPTS) -o $(IIN_DATA)/train.parquet
	$(VENV)/bin/charsim data generate -n 30 --seed 9001 $(DATA_OPTS) -o $(IIN_DATA)/held.parquet
	for a in lstm ff; do \
	  rm -rf runs/models/iin_$$a && \
	  $(VENV)/bin/charsim train iin --data $(IIN_DATA)/train.parquet --config charsim/models/iin_$$a.train.yaml --out runs/models/iin_$$a && \
	  $(VENV)/bin/charsim eval iin --data $(IIN_DATA)/held.parquet --model runs/models/iin_$$a --out runs/models/iin_$$a/eval.json && \
	  $(VPY) -m charsim.iin.card runs/models/iin_$$a charsim/models/iin_$$a \
	    "charsim train iin --data $(IIN_DATA)/train.parquet --config charsim/models/iin_$$a.train.yaml --out runs/models/iin_$$a" \
	  || exit 1; \
	done

# Table 1 with a noisy meta-agent (sigma_test = 0.1) and IINs trained at that noise, on
# the datasets of models-iin (about 40 min on 2 cores): reports/paper_noise0.1/REPORT.md
paper-noise: $(STAMP)
	$(VENV)/bin/charsim train iin --data $(IIN_DATA)/train.parquet --config charsim/models/iin_lstm.train.yaml --noise 0.1 --epochs 40 --out runs/models/iin_lstm_noise0.1 --overwrite
	$(VENV)/bin/charsim train iin --data $(IIN_DATA)/train.parquet --config charsim/models/iin_ff.train.yaml --noise 0.1 --out runs/models/iin_ff_noise0.1 --overwrite
	$(VENV)/bin/charsim eval paper --table1-only --noise 0.1 --held-out $(IIN_DATA)/held.parquet --lstm runs/models/iin_lstm_noise0.1 --ff runs/models/iin_ff_noise0.1 --out reports/paper_noise0.1 --overwrite

# What SUMO's own drivers (the background Krauss types, IDM, ACC) read as, 50 vehicles per
# type (10-25 min on 2 cores, by how busy they are): reports/sumo_drivers/REPORT.md
sumo-drivers: $(STAMP)
	$(VENV)/bin/charsim eval drivers --out reports/sumo_drivers --workers 2 --overwrite

# Every speed and memory goal (world step, online IIN, scale curve, memory, service) from
# one run, as met / not met with ratios; benchmarks are not tests (BENCH_OPTS=--quick).
bench: $(STAMP)
	$(VPY) benchmarks/goals.py $(BENCH_OPTS)

# The co-simulation service on http://127.0.0.1:8000 (web view at /, API docs at /docs).
serve: $(STAMP)
	$(VENV)/bin/charsim serve

# Service overhead vs the same Session in-process, stream latency, sessions per machine.
bench-service: $(STAMP)
	$(VPY) benchmarks/bench_service.py

clean:
	rm -rf $(VENV) build *.egg-info runs .pytest_cache
