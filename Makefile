# Two commands do all set-up on a fresh machine (only Python, compilers and pip needed):
#   make demo   - create .venv, install sim3fit, run the paper's experiments
#   make test   - create .venv, install sim3fit with its dev extras, run the tests; then the same
#                 tests on a portable build (.venv-portable: no -march=native), as CI does
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PORTABLE_VENV ?= .venv-portable
PORTABLE_PY := $(PORTABLE_VENV)/bin/python
OUT ?= out

.PHONY: demo test test-native test-portable bench venv clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(PORTABLE_PY):
	$(PYTHON) -m venv $(PORTABLE_VENV)
	$(PORTABLE_PY) -m pip install --quiet --upgrade pip

venv: $(PY)
	$(PY) -m pip install --quiet -e ".[plot]"
	mkdir -p $(OUT)

demo: venv
	$(VENV)/bin/sim3fit reproduce table2 > $(OUT)/table2.txt && cat $(OUT)/table2.txt
	$(VENV)/bin/sim3fit reproduce table2 --json > $(OUT)/table2.json
	$(VENV)/bin/sim3fit reproduce fig1 --out $(OUT)
	$(VENV)/bin/sim3fit reproduce fig2 --trials 1000 --out $(OUT)
	@echo
	@echo "Done. Table 2: $(OUT)/table2.txt, $(OUT)/table2.json; Fig. 1: $(OUT)/fig1.png (.svg);"
	@echo "Fig. 2: $(OUT)/fig2.png (.svg), its table $(OUT)/fig2.csv and $(OUT)/fig2.json."

test: test-native test-portable

# the default build: compiled for this machine's CPU (-march=native)
test-native: $(PY)
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) -m pytest -q

# the build of a wheel for any x86-64 / aarch64 CPU (SIM3FIT_NATIVE=OFF), in its own venv and build dir
test-portable: $(PORTABLE_PY)
	$(PORTABLE_PY) -m pip install --quiet -e ".[dev]" -C cmake.define.SIM3FIT_NATIVE=OFF -C build-dir=build/portable
	$(PORTABLE_PY) -c "import sim3fit._core as c; assert not c.NATIVE_BUILD, 'the portable venv has a native build'"
	$(PORTABLE_PY) -m pytest -q -p no:cacheprovider

bench: $(PY)
	$(PY) -m pip install --quiet -e ".[dev,bench]"
	$(PY) benchmarks/run.py --out benchmarks/results
	$(PY) benchmarks/fig2.py --out benchmarks/results
	$(PY) benchmarks/scale_out.py --out benchmarks/results
	$(PY) benchmarks/highnoise.py --out benchmarks/results
	$(PY) benchmarks/robust.py --out benchmarks/results
	$(PY) benchmarks/io.py --out benchmarks/results
	$(PY) benchmarks/trajectory.py --out benchmarks/results

clean:
	rm -rf $(VENV) $(PORTABLE_VENV) $(OUT) build *.egg-info src/*.egg-info
