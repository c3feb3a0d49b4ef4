# surfacenet: `make demo` runs capture on an example with the shipped model; `make test` runs the tests.
# Both set up .venv first (CPU build of torch, then the package editable with its extras, and the
# Khronos glTF validator under tools/gltf when npm is there).
# `make blender-check` loads a captured .gltf into Blender (bpy in its own .venv-blender: ~1 GB,
# numpy < 2) and renders a preview.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PY     := $(BIN)/python
STAMP  := $(VENV)/.installed
DATA   ?= ../shared/data
MODEL  ?= models/surfacenet-compact.onnx
# The commit whose training loop and compact-cpu preset trained 0.2.1 (make bench-train's baseline).
BASELINE ?= 4791bc1
# The model `make bench` times beside MODEL (0.2.1's, as its release commit has it).
BENCH_BASELINE ?= 1896c16:models/surfacenet-compact.onnx
# make train: the preset's run in $(RUN), resumed when it has a checkpoint, else started from $(INIT)
# (INIT= trains from scratch). make train-gpu: the same recipe on a CUDA GPU (preset compact-gpu).
PRESET ?= compact-cpu
RUN    ?= runs/$(PRESET)
INIT   ?= models/checkpoints/surfacenet-compact.pt
BLENDER_VENV ?= .venv-blender
BPY_VERSION  ?= 5.0.1
PHOTO  ?= examples/photos/painted_planks.png
# make data: the real-material pool (docs/material-pool.md) from these Debian packages, installed
# with apt-get (as root) unless DEB_ROOT names a folder they were unpacked into (dpkg -x).
POOL_PACKAGES ?= redeclipse-data 0ad-data supertuxkart-data
DEB_ROOT ?= /

.PHONY: install demo test test-fast wheel bench bench-train train train-gpu lint fidelity eval synth clean blender-venv blender-check data chromium

install: $(STAMP)

$(STAMP): setup.cfg pyproject.toml tools/gltf/package.json tools/gltf/package-lock.json \
		tools/viewer/package.json tools/viewer/package-lock.json tools/viewer/entry.js
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU wheel of torch first, so that nothing below pulls a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[train,fit,test]'
	# The glTF validator of the material-file tests (they skip without node).
	if command -v npm >/dev/null; then npm ci --prefix tools/gltf --no-audit --no-fund --silent; \
	else echo "npm not found: the glTF validator tests will be skipped"; fi
	# three.js for `surfacenet view`, bundled into tools/viewer/dist/three.iife.js (the page inlines it).
	if command -v npm >/dev/null; then npm ci --prefix tools/viewer --no-audit --no-fund --silent && \
		npm run --prefix tools/viewer --silent build; \
	else echo "npm not found: surfacenet view and its tests need tools/viewer (npm ci; npm run build)"; fi
	touch $(STAMP)

demo: install
	$(BIN)/surfacenet capture examples/photos/painted_planks.png -o demo_out --format png
	@echo "maps written to demo_out/"

test: install
	$(BIN)/pytest -n 2 -q

test-fast: install
	$(BIN)/pytest -n 2 -q -m "not slow"

# A wheel that carries the default model (setup.py copies models/*.onnx and *.md into the package).
wheel: install
	$(PY) -m pip wheel --no-deps --no-build-isolation -w dist .

lint: install
	$(BIN)/ruff check surfacenet_cli tests benchmarks scripts setup.py

bench: install
	$(PY) benchmarks/bench_capture.py --model $(MODEL) $(if $(BENCH_BASELINE),--model $(BENCH_BASELINE))
	$(PY) benchmarks/bench_synth.py
	# capture-set of 5 photos at 1024² and capture --refine of a 2048² photo: time and peak memory
	$(PY) benchmarks/bench_fit.py

train: install
	@if [ -f $(RUN)/last.pt ]; then set -x; $(BIN)/surfacenet train --resume $(RUN)/last.pt $(TRAIN_ARGS); \
	else set -x; $(BIN)/surfacenet train --preset $(PRESET) -o $(RUN) $(if $(INIT),--init-from $(INIT)) $(TRAIN_ARGS); fi

train-gpu:
	$(MAKE) train PRESET=compact-gpu

bench-train: install
	$(PY) benchmarks/bench_train.py --configs compact --modes auto --real --disc-base 32 --threads 2
	# The real loop of the default preset beside 0.2.1's (its commit's code and preset), one run,
	# each at this machine's fastest precision (bf16 only where the CPU has it natively), in two
	# alternating rounds (a shared machine drifts; each round's ratio is printed).
	$(PY) benchmarks/bench_pipeline.py --preset compact-cpu --baseline $(BASELINE):compact-cpu --rounds 2

fidelity: install
	$(BIN)/surfacenet fidelity --data $(DATA)/des19

eval: install
	$(BIN)/surfacenet eval --model $(MODEL) --split configs/split.json --data $(DATA) --lighting all --bars --photo-sets --json-out eval.json

# Headless Chromium for the browser test of `surfacenet view` (Debian's package; needs root or
# sudo). Without it that test is skipped and says so.
chromium:
	@if command -v chromium >/dev/null || [ -n "$$SURFACENET_CHROMIUM" ]; then echo "chromium: $$(command -v chromium || echo $$SURFACENET_CHROMIUM)"; \
	elif [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	else sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; fi

# The real-material training pool: data/pool/ (ignored) and configs/pool-manifest.json.
data: install
	@if [ "$(DEB_ROOT)" = / ]; then \
		missing=$$(for p in $(POOL_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
		if [ -n "$$missing" ]; then set -x; apt-get install -y --no-install-recommends $$missing; fi; \
	fi
	$(PY) scripts/build_pool.py --root $(DEB_ROOT) --out data/pool --manifest configs/pool-manifest.json

# Blender as a Python module, apart from .venv: it pins numpy < 2, which the capture path's
# OpenImageIO and colour-science do not accept.
blender-venv: $(BLENDER_VENV)/.installed

$(BLENDER_VENV)/.installed:
	test -x $(BLENDER_VENV)/bin/python || $(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install --quiet bpy==$(BPY_VERSION)
	touch $@

# Capture an example photo with its material files, then let Blender import, check and render it.
blender-check: install blender-venv
	$(BIN)/surfacenet capture $(PHOTO) -o blender_out --material gltf,mtlx --model $(MODEL)
	$(BLENDER_VENV)/bin/python scripts/blender_check.py blender_out/$(basename $(notdir $(PHOTO))).gltf \
		--render blender_out/$(basename $(notdir $(PHOTO)))_preview.png
	@echo "preview rendered to blender_out/"

clean:
	rm -rf $(VENV) $(BLENDER_VENV) demo_out blender_out .pytest_cache build dist *.egg-info tools/gltf/node_modules \
		tools/viewer/node_modules tools/viewer/dist
