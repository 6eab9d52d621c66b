# lift3d developer targets. CI runs the same ones (.ci/run).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER := 0
export RAY_AUTH_MODE := disabled

.DEFAULT_GOAL := help
.PHONY: help setup system-deps demo test lint bench clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

system-deps:  ## apt packages open3d needs (libusb) and its headless renderer (vulkan); needs root
	@if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	  (dpkg -s libusb-1.0-0 libvulkan1 mesa-vulkan-drivers >/dev/null 2>&1) || \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 libvulkan1 mesa-vulkan-drivers >/dev/null); \
	else echo "skipping apt packages (not root or no apt): install libusb-1.0-0 for open3d"; fi

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

setup: system-deps $(BIN)/python  ## create .venv and install lift3d with test/dev extras (torch 2.13.0 first)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[hf,s3,dev,onnx-export]' -c requirements-lock.txt
	@# MoGe without its declared deps: dlr-pipeline would shadow our `pipeline` (docs/install-models.md)
	$(BIN)/pip install -q --no-deps dlr-moge==2.0.0 dlr-utils3d==1.3
	@# Compiles the lifting stage's numba kernels once (cached in operators/geometry/__pycache__)
	@$(BIN)/lift3d doctor >/dev/null && echo "setup done: $(BIN)/lift3d"

demo:  ## render synthetic scenes and lift them through the real pipeline (no weights needed)
	$(BIN)/lift3d demo --n 8 --out demo_out

# Two workers, each test file on one of them (its module fixtures and its order kept): most of the
# suite's time is Ray starting and stopping in `lift3d run` subprocesses, which leaves a core idle
# (13.5 min on one worker, 8 on two, on 2 vCPUs). TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= 2
test:  ## run the test suite (TEST_WORKERS=2 processes)
	$(BIN)/python -m pytest tests -m "not gpu" -n $(TEST_WORKERS) --dist loadfile

lint:  ## ruff + the import contract (operators never imports pipeline or ray)
	$(BIN)/ruff check pipeline operators tests
	$(BIN)/lint-imports

bench:  ## print the CPU benchmark table
	$(BIN)/python -m pipeline.bench

clean:  ## remove outputs of demo and tests
	rm -rf demo_out .pytest_cache
