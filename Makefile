# Two commands do all set-up on a fresh machine (only Python, compilers and pip needed):
#   make demo   - create .venv, install sim3fit, run the paper's experiments
#   make docs   - build the docs site (docs/ and the API reference) into build/site, warnings as errors
#   make test   - create .venv, install sim3fit with its dev extras, run the tests on the core this
#                 CPU loads (x86-64-v3 on an AVX2 machine) and again on the base core every CPU runs
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
NATIVE_VENV ?= .venv-native
NATIVE_PY := $(NATIVE_VENV)/bin/python
OUT ?= out

.PHONY: demo test test-native docs wheel bench venv clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(NATIVE_PY):
	$(PYTHON) -m venv $(NATIVE_VENV)
	$(NATIVE_PY) -m pip install --quiet --upgrade pip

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

# the default build: a portable core and, on x86-64, an x86-64-v3 one (sim3fit/_core.py chooses)
test: $(PY)
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) -c "import sim3fit._core as c; print('sim3fit: tests on the', c.VARIANT, 'core')"
	$(PY) -m pytest -q
	@if [ "$$($(PY) -c 'import sim3fit._core as c; print(c.VARIANT)')" != base ]; then \
	  echo "sim3fit: tests on the base core (SIM3FIT_CORE=base)"; \
	  SIM3FIT_CORE=base $(PY) -m pytest -q -p no:cacheprovider; fi

# the docs site: every warning (a broken link, a docstring that does not parse) is an error
docs: $(PY)
	$(PY) -c "import mkdocstrings, sim3fit" 2>/dev/null || $(PY) -m pip install --quiet -e ".[dev]"
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict --quiet

# the wheel of this machine (as cibuildwheel builds it elsewhere), installed in a fresh venv and run
wheel: $(PY)
	$(PY) -m pip install --quiet build
	rm -rf dist build/wheel-venv
	$(PY) -m build --wheel --outdir dist
	$(PYTHON) -m venv build/wheel-venv
	build/wheel-venv/bin/pip install --quiet dist/*.whl
	cd build && wheel-venv/bin/python ../tests/wheel_smoke.py

# the opt-in build for this machine's CPU only (SIM3FIT_NATIVE=ON), in its own venv and build dir
test-native: $(NATIVE_PY)
	$(NATIVE_PY) -m pip install --quiet -e ".[dev]" -C cmake.define.SIM3FIT_NATIVE=ON -C build-dir=build/native
	$(NATIVE_PY) -c "import sim3fit._core as c; assert c.VARIANT == 'native', c.VARIANT"
	$(NATIVE_PY) -m pytest -q -p no:cacheprovider

# OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE, set on some machines, slow numpy's small kernels (the numpy
# Umeyama of the ratios): unset for the benchmarks alone, never for the tests; each result
# records the BLAS it ran on (threadpoolctl)
BENCH_ENV := env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE
bench: $(PY)
	$(PY) -m pip install --quiet -e ".[dev,bench]"
	$(BENCH_ENV) $(PY) benchmarks/run.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/fig2.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/scale_out.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/highnoise.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/robust.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/io.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/trajectory.py --out benchmarks/results
	$(BENCH_ENV) $(PY) benchmarks/variants.py --out benchmarks/results

clean:
	rm -rf $(VENV) $(NATIVE_VENV) $(OUT) build *.egg-info src/*.egg-info
