# Two commands for a fresh machine with only Python >= 3.10 and a C++ compiler:
#   make demo   installs everything into .venv and runs the main job (GRPO on the embedded default)
#   make test   installs everything into .venv and runs the test suite
# TORCH_SPEC picks the torch build when none is installed (default torch==2.13.0, the CPU wheel on
# our machines, a CUDA build elsewhere); an interpreter that already has torch keeps it.

PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
MAX_JOBS ?= 2
PY := $(VENV)/bin/python
EXT_SOURCES := $(wildcard csrc/*.cpp csrc/*.h csrc/cpu/*.cpp csrc/cuda/*.cu csrc/cuda/*.cuh)

.PHONY: install demo test lint clean

$(VENV)/.installed: pyproject.toml setup.py $(EXT_SOURCES)
	@if [ ! -x $(PY) ]; then \
	  if $(PYTHON) -c "import torch" 2>/dev/null; then \
	    echo "[rlwg] torch found in $(PYTHON): the venv will use it (--system-site-packages)"; \
	    $(PYTHON) -m venv --system-site-packages $(VENV); \
	  else \
	    $(PYTHON) -m venv $(VENV); \
	  fi; \
	fi
	$(PY) -m pip install -q --upgrade pip
	@$(PY) -c "import torch" 2>/dev/null || { echo "[rlwg] installing $(TORCH_SPEC)"; $(PY) -m pip install "$(TORCH_SPEC)"; }
	$(PY) -m pip install -q setuptools wheel pybind11 ninja
	MAX_JOBS=$(MAX_JOBS) $(PY) -m pip install --no-build-isolation -e ".[dev,cosmos,lora,datasets]"
	@touch $@

install: $(VENV)/.installed

demo: install
	$(PY) -m rlwg.fit --config configs/grpo.yaml

test: install
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf build *.egg-info rlwg/_C*.so
