# Robotic-fish video-to-model pipeline.  `make all` and `make test` are all you need.
#
#   make all   [VIDEOS=dir] [RESULTS=dir]    the preflight, then every stage; without
#                                            VIDEOS= the default folder videos/ is filled
#                                            with the virtual tank's set when empty (a
#                                            folder given as VIDEOS= is never written)
#   make all DASK_SCHEDULER=tcp://host:port  the same, tracking and estimation sent to a Dask
#                                            cluster's workers (or DASK_SCHEDULER_ADDRESS set)
#   make check [VIDEOS=dir] [RESULTS=dir]    the preflight alone: every problem, one line each
#   make test                                the test suite
#   make bench / bench-gap                   benchmarks -> $(RESULTS)/bench/*.json
#   make overlays                            per trial a contact sheet + MP4 of the track
#   make videos [OUT=dir EFFECT=name SIZE=s SEED=n]  a virtual-tank folder (default set,
#                                            48 trials) in a new or empty folder
#   make tracks | states | identify | validate | gap | report    one stage (and what it needs)
#   VISION_ARGS="--allow-fps-mismatch ..."   extra options of the tracking stage
#   ESTIMATION_ARGS="--options est.yaml"     extra options of the estimation stage
#
# Stages are files in, files out: touching one sidecar re-runs that trial's tracks and
# states and the aggregate stages that read them, nothing else.  `make -j2` is safe.
# Video suffixes count in any case (.mp4, .MP4, .Avi, ...); the sidecar is <trial_id>.json.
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
# extra options of the validation and gap stages, e.g. VALIDATE_ARGS="--curve-frequencies
# 1.6,2.4" GAP_ARGS="--max-nfev 2" (a quick run: the end-to-end test uses them)
VALIDATE_ARGS ?=
GAP_ARGS ?=
# options of the gap stage's measurement calibration, e.g. MEASUREMENT_FLOOR_ARGS="--options
# mf.yaml" (python -m pipeline.gap.measurement_floor --print-options)
MEASUREMENT_FLOOR_ARGS ?=
# `make all` runs its trial layer on WORKERS jobs unless a -j was given on the command line
JOBS_FLAG = $(if $(filter -j%,$(MAKEFLAGS)),,-j$(WORKERS))
EFFECT  ?=
SIZE    ?= 1
SEED    ?= 0
SYNTH_ARGS ?=
# where `make videos` writes (new or empty folder; default: the videos folder)
OUT     ?= $(VIDEOS)
# extra options of the tracking stage, e.g. VISION_ARGS=--allow-fps-mismatch (not a
# prerequisite: changing them does not re-run tracks already made)
VISION_ARGS ?=
# extra options of the estimation stage, e.g. ESTIMATION_ARGS="--options est.yaml" (not a
# prerequisite either)
ESTIMATION_ARGS ?=
export PYTHONDONTWRITEBYTECODE := 1
export MPLBACKEND := Agg

.PHONY: all check test bench bench-gap venv lint videos trials results tracks states identify overlays \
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
# every casing of mp4, avi, mkv (mp4 MP4 Mp4 ...): cameras name their files either way
VIDEO_EXTS  := $(sort $(foreach a,m M,$(foreach b,p P,$(a)$(b)4)) \
                 $(foreach a,a A,$(foreach b,v V,$(foreach c,i I,$(a)$(b)$(c)))) \
                 $(foreach a,m M,$(foreach b,k K,$(foreach c,v V,$(a)$(b)$(c)))))
VIDEO_FILES := $(wildcard $(addprefix $(VIDEOS)/*.,$(VIDEO_EXTS)))
SIDECARS    := $(wildcard $(VIDEOS)/*.json)
# trials with a video and a sidecar; a video without its sidecar (or the reverse) is the
# preflight's to report, in one line, not Make's "No rule to make target"
TRIALS      := $(sort $(filter $(basename $(notdir $(SIDECARS))),$(basename $(notdir $(VIDEO_FILES)))))
TRACKS      := $(TRIALS:%=$(RESULTS)/tracks/%.csv)
STATES      := $(TRIALS:%=$(RESULTS)/states/%.csv)
SRC_COMMON  := pipeline/io.py pipeline/contract.py pipeline/camera.py pipeline/status.py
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

# a virtual-tank folder (refused when OUT holds anything it did not make)
videos: $(STAMP)
	$(PY) -m pipeline.synth --out $(OUT) --seed $(SEED) --workers $(WORKERS) \
	  $(if $(EFFECT),--effect $(EFFECT) --size $(SIZE)) $(SYNTH_ARGS)

# ---------------------------------------------------------------- preflight
# `make check`: every problem of VIDEOS and RESULTS, one line each (exit 1: some trials
# cannot run, 2: the run cannot start).  `make all` runs it first; a stage target run
# alone runs it while the Makefile is read, so before any recipe even under -j (and,
# unlike a prerequisite, it never makes a target out of date).
PREFLIGHT = $(PY) -m pipeline check --videos '$(VIDEOS)' --results '$(RESULTS)'
check: $(STAMP)
	@$(PREFLIGHT)

STAGE_GOALS := tracks states trials identify validate gap report results
ifneq ($(filter $(STAGE_GOALS) $(RESULTS)/%,$(MAKECMDGOALS)),)
ifndef PREFLIGHT_DONE
ifneq ($(wildcard $(STAMP)),)
PREFLIGHT_RC := $(shell $(PREFLIGHT) >&2; echo $$?)
ifeq ($(PREFLIGHT_RC),2)
$(error preflight: the run cannot start, see the lines above)
endif
endif
endif
endif

# ---------------------------------------------------------------- per-trial stages
# (the stem as $$*: Make puts it only for the first % of a prerequisite, and the whole
# $$(wildcard ...) is one, so %.AVI alone would be looked for and a changed .mp4 missed)
$(RESULTS)/tracks/%.csv: $$(wildcard $$(addprefix $(VIDEOS)/$$*.,$(VIDEO_EXTS))) \
                         $(VIDEOS)/%.json $(SRC_VISION) | $(STAMP)
	$(PY) -m pipeline.vision --videos $(VIDEOS) --out $(RESULTS)/tracks $(VISION_ARGS) $*

$(RESULTS)/states/%.csv: $(RESULTS)/tracks/%.csv $(VIDEOS)/%.json $(SRC_EST) | $(STAMP)
	$(PY) -m pipeline.estimation --tracks $(RESULTS)/tracks --videos $(VIDEOS) \
	  --out $(RESULTS)/states $(ESTIMATION_ARGS) $*

# checks by eye: per trial a contact sheet of 12 frames and the video with the track drawn
# (joint chain, heading, CM, fin tip, quality flag)
OVERLAYS := $(TRIALS:%=$(RESULTS)/overlays/%.png)
$(RESULTS)/overlays/%.png: $(RESULTS)/tracks/%.csv $(VIDEOS)/%.json pipeline/vision/overlay.py \
                           | $(STAMP)
	@mkdir -p $(@D)
	$(PY) -m pipeline.vision.overlay $(firstword $(wildcard $(addprefix $(VIDEOS)/$*.,$(VIDEO_EXTS)))) \
	  $< --sidecar $(VIDEOS)/$*.json --out $@ --frames 12 --mp4 $(@D)/$*.mp4
overlays: $(OVERLAYS)

tracks: $(TRACKS)
states: $(STATES)
trials: $(STATES)

# ---------------------------------------------------------------- aggregate stages
# (they read whatever states exist: a trial that failed upstream is reported, not fatal)
EXISTING_STATES = $(wildcard $(RESULTS)/states/*.csv)
# a trial whose tracking or estimation now fails writes <id>.error (old states may stay on
# disk under -k): its appearance reruns the aggregate stages, which then leave it out
# (identification too: a trial whose sidecar broke is no longer among IDENT_IDS)
FAILURE_RECORDS = $(wildcard $(RESULTS)/tracks/*.error $(RESULTS)/states/*.error)

# (the default fit spans the folder's trials and checks the rest held out: every state)
$(RESULTS)/identification/params.json: $$(IDENT_STATES) $$(EXISTING_STATES) $$(FAILURE_RECORDS) \
                                       $(SRC_IDENT) | $(STAMP)
	$(PY) -m pipeline.identification --states $(RESULTS)/states --videos $(VIDEOS) \
	  --out $@ --workers $(IDENT_WORKERS) $(IDENT_ARGS)

$(RESULTS)/validation/table5.csv: $(RESULTS)/identification/params.json $$(EXISTING_STATES) \
                                  $$(FAILURE_RECORDS) $(SRC_REPORT) | $(STAMP)
	$(PY) -m pipeline.report validate --states $(RESULTS)/states --videos $(VIDEOS) \
	  --params $< --out $(RESULTS)/validation $(VALIDATE_ARGS)

# the measurement chain's own gait-locked lines: virtual-tank copies of a few of the
# folder's trials (its cameras, resolution, fps, settings) through tracking and estimation
# (pipeline.gap.measurement_floor); reads the sidecars and the videos' size only
MEASUREMENT_FLOOR := $(RESULTS)/gap/measurement_floor.json
$(MEASUREMENT_FLOOR): $(SIDECARS) $(SRC_VISION) $(SRC_EST) $(wildcard pipeline/synth/*.py) \
                      pipeline/gap/measurement.py pipeline/gap/measurement_floor.py | $(STAMP)
	$(PY) -m pipeline.gap.measurement_floor --videos $(VIDEOS) --out $@ --workers $(WORKERS) \
	  --vision-args='$(VISION_ARGS)' --estimation-args='$(ESTIMATION_ARGS)' $(MEASUREMENT_FLOOR_ARGS)

$(RESULTS)/gap/diagnosis.json: $(RESULTS)/identification/params.json $$(EXISTING_STATES) \
                               $$(FAILURE_RECORDS) $(SRC_GAP) $(MEASUREMENT_FLOOR) | $(STAMP)
	$(PY) -m pipeline.gap --states $(RESULTS)/states --videos $(VIDEOS) --params $< \
	  --out $(RESULTS)/gap --workers $(WORKERS) --max-trials $(GAP_MAX_TRIALS) \
	  --measurement-floor $(MEASUREMENT_FLOOR) $(GAP_ARGS)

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
# 1) the default videos when VIDEOS is the default folder and holds none (a folder given
# as VIDEOS= is never written); 2) the preflight: stop when the run cannot start; 3)
# every trial (-k: one bad video does not stop the others); 4) the aggregate stages on
# what succeeded; 5) the status of every trial: exit non-zero if any failed.
DEFAULT_VIDEOS := $(if $(filter file,$(origin VIDEOS)),yes,$(filter videos videos/ ./videos,$(VIDEOS)))
SUB_MAKE = $(MAKE) --no-print-directory $(JOBS_FLAG) PREFLIGHT_DONE=1
# the trial layer on a Dask cluster's workers instead (pipeline.cluster: each worker runs
# this Makefile for one trial, over a folder every node sees) when DASK_SCHEDULER_ADDRESS
# is set or DASK_SCHEDULER=tcp://host:port|scheduler-file is given
DASK_SCHEDULER ?= $(DASK_SCHEDULER_ADDRESS)
TRIAL_LAYER = $(if $(DASK_SCHEDULER),$(PY) -m pipeline.cluster --no-preflight \
  --scheduler '$(DASK_SCHEDULER)' --videos '$(VIDEOS)' --results '$(RESULTS)' --venv '$(VENV)' \
  $(if $(VISION_ARGS),--make-var 'VISION_ARGS=$(VISION_ARGS)') \
  $(if $(ESTIMATION_ARGS),--make-var 'ESTIMATION_ARGS=$(ESTIMATION_ARGS)'),$(SUB_MAKE) -k trials)
all: $(STAMP)
	$(if $(DEFAULT_VIDEOS),$(PY) -m pipeline.synth --out $(VIDEOS) --if-empty --seed $(SEED) \
	  --workers $(WORKERS))
	@$(PREFLIGHT); pre=$$?; if [ $$pre -ge 2 ]; then exit $$pre; fi; \
	 $(TRIAL_LAYER); rc=$$?; \
	 $(SUB_MAKE) results || exit $$?; \
	 $(PY) -m pipeline status --videos '$(VIDEOS)' --results '$(RESULTS)'; st=$$?; \
	 if [ $$rc -ne 0 ] || [ $$pre -ne 0 ] || [ $$st -ne 0 ]; then \
	   echo "make all: some trials failed (listed above); the results use the rest" >&2; \
	   exit 1; fi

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
# video route (each effect at 2x and 4x and the clean folders, through rendered video),
# then the model-form mismatch folders; each part records its wall time in gap.json
# (the budget is 60 minutes for all three on 2 cores)
$(BENCH)/gap.json: $(SRC_GAP) pipeline/bench/mismatch.py $(wildcard $(BENCH)/vision.json) \
                   | $(STAMP)
	$(PY) -m pipeline.gap.bench --error-model $(BENCH)/vision.json --out $@
	$(PY) -m pipeline.gap.bench --video-only --error-model $(BENCH)/vision.json --out $@
	$(PY) -m pipeline.bench.mismatch --out $(BENCH) --video --into $@

bench: $(BENCH)/simulator.json $(BENCH)/synth.json $(BENCH)/vision.json \
       $(BENCH)/identification.json $(BENCH)/pipeline.json
bench-gap: $(BENCH)/gap.json

clean-results:
	rm -rf $(RESULTS)/tracks $(RESULTS)/states $(RESULTS)/identification \
	  $(RESULTS)/validation $(RESULTS)/gap $(RESULTS)/figures $(RESULTS)/report.md
