# gadget_jax: every target installs first if needed (idempotent).
PY := .venv/bin/python
STAMP := .venv/.installed
export JAX_PLATFORMS ?= cpu
DATA ?= data/train
RUN ?= runs/train_small
WORKERS ?= $(shell nproc)

.PHONY: install test test-all lint fmt check demo bench data testsets train eval

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

# two pytest workers (pytest-xdist): on the 2-core CI the default suite took 558 s against 750 s in one process
# (2026-12-24, 559 tests, beside a niced background job); TEST_WORKERS=0 runs it in one process
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n $(TEST_WORKERS) tests

test-all: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) tests

lint: $(STAMP)
	$(PY) -m ruff check gadget_jax experiments tests robots

fmt: $(STAMP)
	$(PY) -m ruff format gadget_jax experiments tests robots

check: lint test

demo: $(STAMP)
	$(PY) -m experiments.demo

# the building blocks, then plan end to end on BENCH_N test problems of each family beside RRTConnect
# (results/bench/plan_<device>.json; resumes)
BENCH_N ?= 100
bench: $(STAMP)
	$(PY) -m experiments.bench.precision --num-configs 64
	$(PY) -m experiments.bench
	$(PY) -m experiments.bench.plan --num-problems $(BENCH_N)

# the full expert dataset (10,000 sphere scenes, resumable) and the held-out test sets
data: $(STAMP)
	$(PY) -m experiments.data.make_data --out $(DATA) --num-scenes 10000 --workers $(WORKERS)
	$(PY) -m experiments.data.make_testsets --out data/testsets --workers $(WORKERS)

testsets: $(STAMP)
	$(PY) -m experiments.data.make_testsets --out data/testsets --workers $(WORKERS)

# CPU training with the small preset (resumes when $(RUN) has a checkpoint); DATA=data/demo works too
train: $(STAMP)
	$(PY) -m experiments.train --data $(DATA) --out $(RUN) --preset small

# the paper's learned baselines (MPNet, DP3; docs/baselines.md) on $(DATA), one after the other, each resuming from
# runs/<model>_$(BASELINE_PRESET); BASELINE_PRESET=full is the GPU configuration
BASELINE_PRESET ?= small
.PHONY: train-baselines baseline-checkpoints
# the committed MPNet and DP3 weights are held by a commit, not the tree (docs/results.md); this restores them
baseline-checkpoints:
	git archive f881af6 checkpoints/mpnet_panda/checkpoints checkpoints/dp3_panda/checkpoints | tar x
	git archive 0f8e5ca2cd1ae300b9383c1a70f93613cab7a9f9 checkpoints/mpnet_panda_full/checkpoints | tar x
	git archive ef7401384a186a0363c16bcce08a8f02db78d8f7 checkpoints/dp3_panda_full/checkpoints | tar x

train-baselines: $(STAMP)
	$(PY) -m experiments.train --model mpnet --data $(DATA) --out runs/mpnet_$(BASELINE_PRESET) --preset $(BASELINE_PRESET)
	$(PY) -m experiments.train --model dp3 --data $(DATA) --out runs/dp3_$(BASELINE_PRESET) --preset $(BASELINE_PRESET)

# a GADGET trajectory on the demo problem, executed in MuJoCo physics, as a GIF (MuJoCo's renderer: OSMesa on a
# CPU, EGL on a GPU; matplotlib frames when neither starts): docs/figures/studies/video_demo.gif
.PHONY: video video-pipeline
video: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=$${PYOPENGL_PLATFORM:-$${MUJOCO_GL:-osmesa}} $(PY) -m experiments.studies.video

# scan -> twin -> plan -> execute of a shelf and a cage test problem (experiments.studies.pipeline_families), as GIFs
video-pipeline: $(STAMP)
	for q in shelf:5 cage:2; do MUJOCO_GL=$${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=$${PYOPENGL_PLATFORM:-$${MUJOCO_GL:-osmesa}} \
		$(PY) -m experiments.studies.video --pipeline $$q --width 240 --height 180 --fps 5 --colors 32 || exit 1; done
