# Two entry points, each doing its own set-up on a fresh clone:
#   make demo   fits the bundled sample panoramas (examples/hdri) and writes out/lights.jsonl
#   make test   runs the whole test suite (with the ray extra, so tests/test_ray.py runs)
PYTHON ?= python3
VENV ?= .venv
# The CPU build of torch; override (e.g. TORCH_SPEC=torch) where another build is wanted.
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin

.PHONY: demo test lint bench setup check-native

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q --disable-pip-version-check -e ".[test,ray]"
	touch $@

demo: $(VENV)/.installed
	mkdir -p out
	$(BIN)/lightfit fit examples/hdri --lights 4 --out out/lights.jsonl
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
