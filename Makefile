# sinroute: `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.sinroute-installed
# The CPU wheel of PyTorch lies on disk on these machines; an unpinned torch would pull a CUDA build.
TORCH  ?= torch==2.13.0

.PHONY: demo test install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[dev,sionna]"
	# compile the tracer's numba kernels once (cached), so the first trace does not wait for it
	$(PY) -c "import raytrace.tracer as t; t.warm_up()"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sinroute demo --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf runs .pytest_cache .hypothesis
