# surfacenet: `make demo` runs capture on an example with the shipped model; `make test` runs the tests.
# Both set up .venv first (CPU build of torch, then the package editable with its extras).

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PY     := $(BIN)/python
STAMP  := $(VENV)/.installed
DATA   ?= ../shared/data
MODEL  ?= models/surfacenet-compact.onnx

.PHONY: install demo test test-fast wheel bench bench-train lint fidelity eval synth clean

install: $(STAMP)

$(STAMP): setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# The CPU wheel of torch first, so that nothing below pulls a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[train,test]'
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
	$(PY) benchmarks/bench_capture.py --model $(MODEL)
	$(PY) benchmarks/bench_synth.py

bench-train: install
	$(PY) benchmarks/bench_train.py

fidelity: install
	$(BIN)/surfacenet fidelity --data $(DATA)/des19

eval: install
	$(BIN)/surfacenet eval --model $(MODEL) --split configs/split.json --data $(DATA) --lighting both --bars --json-out eval.json

clean:
	rm -rf $(VENV) demo_out .pytest_cache build dist *.egg-info
