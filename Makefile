# Two entry points, each doing its own set-up on a fresh clone:
#   make demo   fits the bundled sample panoramas (examples/hdri) and writes out/lights.jsonl
#   make test   runs the whole test suite (with the ray extra, so tests/test_ray.py runs)
PYTHON ?= python3
VENV ?= .venv
# The CPU build of torch; override (e.g. TORCH_SPEC=torch) where another build is wanted.
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin

.PHONY: demo test lint bench setup setup-blender check-native

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml export/js/package-lock.json
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q --disable-pip-version-check -e ".[test,ray]"
	# The JavaScript clients the export tests run (glTF-Validator, three.js), pinned by the lock.
	if command -v npm >/dev/null; then npm ci --prefix export/js --no-audit --no-fund --loglevel=error; \
	else echo "npm not found: the tests that need node will skip"; fi
	touch $@

# Optional: Blender as a Python module for tests/test_engines.py's Blender test (which skips
# without it), in a venv of its own: bpy 4.5 wants numpy < 2 and Python 3.11, and is ~1 GB.
BPY_SPEC ?= bpy==4.5.*
setup-blender: .venv-blender/.installed

.venv-blender/.installed:
	test -x .venv-blender/bin/python || python3.11 -m venv .venv-blender
	.venv-blender/bin/python -m pip install -q --disable-pip-version-check "$(BPY_SPEC)"
	touch $@

demo: $(VENV)/.installed
	mkdir -p out
	$(BIN)/lightfit fit examples/hdri --lights 4 --out out/lights.jsonl --force
	@echo "wrote out/lights.jsonl"

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check lightfit_torch tests bench export

bench: $(VENV)/.installed
	$(BIN)/python bench/fit_quality.py
	$(BIN)/python bench/fit_throughput.py
	$(BIN)/python bench/library_throughput.py
	$(BIN)/python bench/prepare_time.py
	$(BIN)/python bench/onnx_throughput.py
	$(BIN)/python bench/render_fps.py

# The compiled kernel under AddressSanitizer and UBSan (every entry point; minutes to build, so
# not part of `make test`), and its strict build (-Wall -Wextra -Werror, also in `make test`).
check-native: $(VENV)/.installed
	LIGHTFIT_SANITIZE=1 $(BIN)/python -m pytest -q -rs tests/test_native.py \
		-k "sanitizers or built_once" --durations=0
