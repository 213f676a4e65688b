# Set-up, example and tests of bsblc_mi. `make example` and `make test` are all a newcomer needs.
#
# Python: `python3`, unless that is a Debian/Ubuntu system interpreter that refuses pip installs
# (PEP 668 "externally managed"); then a virtual environment in $(VENV) is created and used.
# Override with `make test PYTHON=/path/to/python`.

SYS_PYTHON ?= python3
VENV ?= .venv
EXTERNALLY_MANAGED := $(shell $(SYS_PYTHON) -c "import os, sys, sysconfig; \
  print(int(sys.prefix == sys.base_prefix and \
  os.path.exists(os.path.join(sysconfig.get_path('stdlib'), 'EXTERNALLY-MANAGED'))))" 2>/dev/null)
ifeq ($(EXTERNALLY_MANAGED),1)
PYTHON ?= $(VENV)/bin/python
else
PYTHON ?= $(SYS_PYTHON)
endif
# Optional dependency groups to install: the tests' and the comparison tools' (whose tests run too).
EXTRAS ?= test,compare
# Where the build tools are already installed (a development machine), build without isolation:
# no download, and the same build/ cache as `pip install --no-build-isolation -e .`.
HAVE_BUILD_TOOLS := $(shell $(PYTHON) -c "import scikit_build_core, nanobind" >/dev/null 2>&1 && echo 1)
PIP_FLAGS ?= $(if $(HAVE_BUILD_TOOLS),--no-build-isolation)
# apt-get as root, else through sudo.
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
EXAMPLE_INTEGRATOR ?= lvc_bpt

.PHONY: setup llvm install example test test-all clean

setup: llvm install

# Dr.Jit 1.5's LLVM backend aborts with Debian 12's default libLLVM 15 ("Cannot select
# fminimum"); libLLVM 19 works and Dr.Jit finds it by itself.
llvm:
	@if ls /usr/lib/*/libLLVM-19.so* >/dev/null 2>&1; then \
	  echo "libLLVM 19: found"; \
	elif command -v apt-get >/dev/null 2>&1; then \
	  $(SUDO) apt-get update && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y libllvm19; \
	else \
	  echo "warning: libLLVM 19 not found and no apt-get: install libLLVM >= 16 and set" \
	       "DRJIT_LIBLLVM_PATH to it (or use a cuda_ad_* variant)" >&2; \
	fi

$(VENV)/bin/python:
	$(SYS_PYTHON) -m venv $(VENV)

# Editable install: the package imports from this tree (and pytest run from the repository root
# finds the same package, compiled native module included); the C++ part is built into build/.
install: $(if $(filter $(VENV)/bin/python,$(PYTHON)),$(VENV)/bin/python)
	$(PYTHON) -m pip install $(PIP_FLAGS) -e ".[$(EXTRAS)]"

example: setup
	$(PYTHON) -m bsblc_mi render examples/scenes/cornell_box.xml --integrator $(EXAMPLE_INTEGRATOR) \
	  --param max_depth=8 --spp 16 -o out/cornell_$(EXAMPLE_INTEGRATOR).exr

test: setup
	$(PYTHON) -m pytest

# Also the slow statistical and image tests.
test-all: setup
	$(PYTHON) -m pytest -m ''

clean:
	rm -rf build out .pytest_cache
