# Robotic-fish video-to-model pipeline.  `make all` and `make test` are all you need.
#
#   make all   [VIDEOS=dir] [RESULTS=dir]    every stage; makes the default synthetic
#                                            videos first when VIDEOS holds none
#   make test                                the test suite
#   make bench / bench-gap                   benchmarks -> $(RESULTS)/bench/*.json
#   make videos [EFFECT=name SIZE=s SEED=n]  a virtual-tank folder (default set, 48 trials)
#   make tracks | states | identify | validate | gap | report    one stage (and what it needs)
#
# Stages are files in, files out: touching one sidecar re-runs that trial's tracks and
# states and the aggregate stages that read them, nothing else.  `make -j2` is safe.
SHELL := /bin/bash
.DELETE_ON_ERROR:
.SUFFIXES:
.SECONDEXPANSION:

PYTHON_BOOT ?= python3
VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
VIDEOS  ?= videos
RESULTS ?= results
WORKERS ?= 2
# one identification trial (the default) fits faster in-process than on a pool whose
# workers each JIT-compile the simulator first; raise it for joint fits of many trials
IDENT_WORKERS ?= 1
# extra identification options, e.g. IDENT_ARGS="--bootstrap 50 --initial-heading estimated"
IDENT_ARGS ?= --bootstrap 20
# trials the gap candidates are refitted on (stratified subset; 0 = all)
GAP_MAX_TRIALS ?= 12
# `make all` runs its trial layer on WORKERS jobs unless a -j was given on the command line
JOBS_FLAG = $(if $(filter -j%,$(MAKEFLAGS)),,-j$(WORKERS))
EFFECT  ?=
SIZE    ?= 1
SEED    ?= 0
SYNTH_ARGS ?=
export PYTHONDONTWRITEBYTECODE := 1
export MPLBACKEND := Agg

.PHONY: all test bench bench-gap venv lint videos trials results tracks states identify \
        validate gap report model-paper sweep clean-results

# ---------------------------------------------------------------- environment
$(STAMP): pyproject.toml
	$(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

venv: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check pipeline tests

# ---------------------------------------------------------------- inputs
VIDEO_FILES := $(wildcard $(VIDEOS)/*.mp4 $(VIDEOS)/*.avi $(VIDEOS)/*.mkv)
TRIALS      := $(sort $(basename $(notdir $(VIDEO_FILES))))
TRACKS      := $(TRIALS:%=$(RESULTS)/tracks/%.csv)
STATES      := $(TRIALS:%=$(RESULTS)/states/%.csv)
SRC_COMMON  := pipeline/io.py pipeline/contract.py pipeline/camera.py
SRC_VISION  := $(wildcard pipeline/vision/*.py) $(SRC_COMMON)
SRC_EST     := $(wildcard pipeline/estimation/*.py) $(SRC_COMMON)
SRC_MODEL   := $(wildcard pipeline/model/*.py)
SRC_IDENT   := $(wildcard pipeline/identification/*.py) $(SRC_MODEL) $(SRC_COMMON)
SRC_REPORT  := $(wildcard pipeline/report/*.py) $(SRC_IDENT)
SRC_GAP     := $(wildcard pipeline/gap/*.py) \
               pipeline/synth/measurement.py pipeline/cache.py $(SRC_IDENT)
# identification trials: sidecar role, else JN1 omega=28 xi=70 (asked once per make run)
IDENT_IDS    = $(shell $(PY) -m pipeline roles $(VIDEOS) 2>/dev/null)
IDENT_STATES = $(IDENT_IDS:%=$(RESULTS)/states/%.csv)

# a virtual-tank folder; `make all` calls it when $(VIDEOS) holds no video
videos: $(STAMP)
	$(PY) -m pipeline.synth --out $(VIDEOS) --seed $(SEED) --workers $(WORKERS) \
	  $(if $(EFFECT),--effect $(EFFECT) --size $(SIZE)) $(SYNTH_ARGS)

# ---------------------------------------------------------------- per-trial stages
$(RESULTS)/tracks/%.csv: $$(wildcard $(VIDEOS)/%.mp4 $(VIDEOS)/%.avi $(VIDEOS)/%.mkv) \
                         $(VIDEOS)/%.json $(SRC_VISION) | $(STAMP)
	$(PY) -m pipeline.vision --videos $(VIDEOS) --out $(RESULTS)/tracks $*

$(RESULTS)/states/%.csv: $(RESULTS)/tracks/%.csv $(VIDEOS)/%.json $(SRC_EST) | $(STAMP)
	$(PY) -m pipeline.estimation --tracks $(RESULTS)/tracks --videos $(VIDEOS) \
	  --out $(RESULTS)/states $*

tracks: $(TRACKS)
states: $(STATES)
trials: $(STATES)

# ---------------------------------------------------------------- aggregate stages
# (they read whatever states exist: a trial that failed upstream is reported, not fatal)
EXISTING_STATES = $(wildcard $(RESULTS)/states/*.csv)

$(RESULTS)/identification/params.json: $$(IDENT_STATES) $(SRC_IDENT) | $(STAMP)
	$(PY) -m pipeline.identification --states $(RESULTS)/states --videos $(VIDEOS) \
	  --out $@ --workers $(IDENT_WORKERS) $(IDENT_ARGS)

$(RESULTS)/validation/table5.csv: $(RESULTS)/identification/params.json $$(EXISTING_STATES) \
                                  $(SRC_REPORT) | $(STAMP)
	$(PY) -m pipeline.report validate --states $(RESULTS)/states --videos $(VIDEOS) \
	  --params $< --out $(RESULTS)/validation

$(RESULTS)/gap/diagnosis.json: $(RESULTS)/identification/params.json $$(EXISTING_STATES) \
                               $(SRC_GAP) | $(STAMP)
	$(PY) -m pipeline.gap --states $(RESULTS)/states --videos $(VIDEOS) --params $< \
	  --out $(RESULTS)/gap --workers $(WORKERS) --max-trials $(GAP_MAX_TRIALS)

$(RESULTS)/report.md: $(RESULTS)/validation/table5.csv $(RESULTS)/gap/diagnosis.json \
                      $(SRC_REPORT) | $(STAMP)
	$(PY) -m pipeline.report report --validation $(RESULTS)/validation \
	  --params $(RESULTS)/identification/params.json --videos $(VIDEOS) \
	  --figures $(RESULTS)/figures --gap-section $(RESULTS)/gap/report_section.md --out $@

identify: $(RESULTS)/identification/params.json
validate: $(RESULTS)/validation/table5.csv
gap: $(RESULTS)/gap/diagnosis.json
report: $(RESULTS)/report.md
results: $(RESULTS)/report.md $(RESULTS)/model_vs_paper.md

# ---------------------------------------------------------------- everything
# 1) default videos when the folder is empty; 2) every trial (-k: one bad video does
# not stop the others); 3) the aggregate stages on what succeeded; exit non-zero if
# any trial failed.
all: $(STAMP)
	$(PY) -m pipeline.synth --out $(VIDEOS) --if-empty --seed $(SEED) --workers $(WORKERS)
	@$(MAKE) --no-print-directory $(JOBS_FLAG) -k trials; rc=$$?; \
	 $(MAKE) --no-print-directory $(JOBS_FLAG) results || exit $$?; \
	 if [ $$rc -ne 0 ]; then echo "make all: some trials failed (see above); results use the rest" >&2; fi; \
	 exit $$rc

# ---------------------------------------------------------------- model side
$(RESULTS)/model/sweep.csv: $(SRC_MODEL) | $(STAMP)
	$(PY) -m pipeline.model.sweep --out $@

$(RESULTS)/model_vs_paper.md: $(SRC_MODEL) | $(STAMP)
	$(PY) -m pipeline.model.paper --out $@

sweep: $(RESULTS)/model/sweep.csv
model-paper: $(RESULTS)/model_vs_paper.md

# ---------------------------------------------------------------- benchmarks
BENCH := $(RESULTS)/bench
$(BENCH)/simulator.json: $(SRC_MODEL) pipeline/bench/simulator.py | $(STAMP)
	$(PY) -m pipeline.bench.simulator --out $@

$(BENCH)/synth.json: $(wildcard pipeline/synth/*.py) pipeline/bench/synth.py | $(STAMP)
	$(PY) -m pipeline.bench.synth --out $@

$(BENCH)/vision.json: $(SRC_VISION) $(SRC_EST) pipeline/bench/vision.py | $(STAMP)
	$(PY) -m pipeline.bench.vision --out $@ --videos $(VIDEOS) --results $(RESULTS)

$(BENCH)/identification.json: $(SRC_IDENT) pipeline/bench/identification.py | $(STAMP)
	$(PY) -m pipeline.bench.identification --out $@ --videos $(VIDEOS) --results $(RESULTS)

$(BENCH)/pipeline.json: pipeline/bench/pipeline.py Makefile | $(STAMP)
	$(PY) -m pipeline.bench.pipeline --out $@

# the blind grid (state-space route, noise from the vision bench's error model), then the
# video route (each effect at 2x through rendered video) as a second run: together they
# stay inside the 60-minute budget on 2 cores
$(BENCH)/gap.json: $(SRC_GAP) $(wildcard $(BENCH)/vision.json) | $(STAMP)
	$(PY) -m pipeline.gap.bench --error-model $(BENCH)/vision.json --out $@
	$(PY) -m pipeline.gap.bench --video-only --error-model $(BENCH)/vision.json --out $@

bench: $(BENCH)/simulator.json $(BENCH)/synth.json $(BENCH)/vision.json \
       $(BENCH)/identification.json $(BENCH)/pipeline.json
bench-gap: $(BENCH)/gap.json

clean-results:
	rm -rf $(RESULTS)/tracks $(RESULTS)/states $(RESULTS)/identification \
	  $(RESULTS)/validation $(RESULTS)/gap $(RESULTS)/figures $(RESULTS)/report.md
