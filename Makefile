# Two commands do all set-up on a fresh machine (only Python, compilers and pip needed):
#   make demo   - create .venv, install sim3fit, run the paper's experiments
#   make test   - create .venv, install sim3fit with its dev extras, run the tests
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= out

.PHONY: demo test bench venv clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

venv: $(PY)
	$(PY) -m pip install --quiet -e ".[plot]"

demo: venv
	$(VENV)/bin/sim3fit reproduce table2

test: $(PY)
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) -m pytest -q

bench: $(PY)
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) benchmarks/run.py --out benchmarks/results

clean:
	rm -rf $(VENV) $(OUT) build *.egg-info src/*.egg-info
