# StiseBench: `make demo` and `make test` do all set-up on a fresh machine.
PYTHON  ?= python3.11
VENV    ?= .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
# Headless rendering: EGL (Mesa llvmpipe on CPU, the GPU where there is one). Override with MUJOCO_GL=osmesa|glfw.
export MUJOCO_GL ?= egl
# A CPU build of torch may lie on local disk; let pip see it where it exists.
ifneq ($(wildcard /opt/wheels),)
export PIP_FIND_LINKS ?= /opt/wheels
endif

.PHONY: setup demo test test-all bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/stise demo

# The suite runs its modules on TEST_WORKERS processes (pytest-xdist; default: one per core this process
# may use, as nproc counts them without the OpenMP limits it also honours: CPU affinity, so a container's
# cpuset, where xdist's "auto" may count the host's cores), each module whole on one of them, so its
# module-scoped fixtures are built once. TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= $(shell env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo auto)
TEST_FLAGS   := -n $(TEST_WORKERS) --dist loadfile

test: setup
	$(PY) -m pytest $(TEST_FLAGS)

test-all: setup
	$(PY) -m pytest $(TEST_FLAGS) -m ''

bench: setup
	$(PY) -m benchmarks --out benchmarks/results.json

clean:
	rm -rf $(VENV) .pytest_cache
