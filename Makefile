# hmlfd: the two commands of the README.
#   make demo   set up .venv (first time) and run the main job on the embedded default scene
#               (make demo QUICK=1: a small size for a first look in minutes)
#   make test   set up .venv (first time) and run the test suite
#               (make test TEST_WORKERS=1: in one process)
#   make peers  install the peer learners (robomimic's trainer, LeRobot) into .venv; optional:
#               the tests of their bridges skip without it (CI installs it)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUN    ?= runs/demo
QUICK  ?=
# test processes (pytest-xdist): most tests simulate on one core, so two share a 2-core machine
TEST_WORKERS ?= 2

PEERS  := $(VENV)/.peers-installed

.PHONY: demo test bench setup peers clean-runs

setup: $(STAMP)

# torch==2.13.0 is the CPU build that lies on these machines' disk; the pin in pyproject.toml
# keeps pip from pulling a multi-GB CUDA build. robomimic comes without its dependencies: the
# tests open our datasets with its reader (robomimic.utils.dataset), which needs none of them,
# and its torchvision pin would pull a CUDA torch.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test,bench,segment]'
	$(BIN)/pip install --quiet --disable-pip-version-check --no-deps robomimic==0.3.0
	touch $(STAMP)

# torchvision 0.28 is the one made for torch 2.13; its compiled operators still fail to load beside
# our CPU build, which hmlfd/peers/imports.py works around. lerobot 0.4.4 is the newest for
# Python 3.11; its metadata pins torch<2.11, so it comes without its dependencies (pyproject's
# `peers` extra lists what it imports).
peers: $(PEERS)

$(PEERS): $(STAMP) pyproject.toml
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test,bench,segment,peers]'
	$(BIN)/pip install --quiet --disable-pip-version-check --no-deps torchvision==0.28.0 lerobot==0.4.4
	$(BIN)/python -c "from hmlfd.peers.imports import peers_installed; assert peers_installed(), 'the peers do not import'"
	touch $(PEERS)

demo: $(STAMP)
	$(BIN)/python scripts/main_job.py --out $(RUN) $(if $(QUICK),--quick)

test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS)

bench: $(STAMP)
	$(BIN)/python benchmarks/ik.py
	$(BIN)/python benchmarks/record.py
	$(BIN)/python benchmarks/gpn.py
	$(BIN)/python benchmarks/piles.py
	$(BIN)/python benchmarks/train.py
	$(BIN)/python benchmarks/replay.py
	$(BIN)/python benchmarks/fanout.py

clean-runs:
	rm -rf runs
