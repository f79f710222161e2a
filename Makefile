# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
#
# Run outputs go to out/ (ignored by git), so a clone stays clean: `make demo` -> out/demo,
# `make figures` -> out/figures, `make bench` -> out/bench/results.json. The committed
# docs/figures/* and benchmarks/results.json are published results; they change only on
# purpose, with `make publish-figures` (both experiments into docs/figures) and
# `make publish-bench` (the benchmark suite into benchmarks/results.json).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.installed-bench
OUT := out
STATIC_SCENARIOS := paper_static paper_static_literal

.PHONY: demo demo-fleet demo-warehouse test bench venv clean figures publish-figures publish-bench chaos \
	experiment2 wireless

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# the bench extra on top of the test install, once per change of pyproject.toml
$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	touch $(BENCH_STAMP)

venv: $(STAMP)

# make demo SECURE=1: the same demo over TLS with access control (a temporary identity folder)
demo: $(STAMP)
	$(PY) -m ccd_server.tools.demo --config configs/paper_dynamic.toml --out $(OUT)/demo $(if $(SECURE),--secure)

# the live fleet demo: ROBOTS robots crossing configs/fleet.toml, real processes -> out/fleet (~2.5 min)
ROBOTS ?= 10
FLEET_SEED ?= 0
demo-fleet: $(STAMP)
	$(PY) -m ccd_server.tools.fleet_demo --config configs/fleet.toml --robots $(ROBOTS) --seed $(FLEET_SEED) --out $(OUT)/fleet

# the warehouse live (issue 14): configs/warehouse.toml (tiled CCD, 2 node processes, 10,000 sonars)
# and 20 robots -> out/warehouse (~4 min)
demo-warehouse: $(STAMP)
	$(PY) -m ccd_server.tools.warehouse_run --config configs/warehouse.toml --out $(OUT)/warehouse

# experiment 2 as statistics: 4 layouts x 20 seeds x 4 modes in simulated time -> out/experiment2 (~8 min)
experiment2: $(STAMP)
	$(VENV)/bin/ccd-server experiment2 --out $(OUT)/experiment2

# crosstalk, firing schedule and lossy links (docs/WIRELESS.md) -> out/wireless (~2-4 min)
wireless: $(STAMP)
	$(PY) -m ccd_server.tools.wireless_study --out $(OUT)/wireless

test: $(STAMP)
	.ci/ensure_chromium
	$(PY) -m mypy
	$(PY) -m pytest -q

bench: $(BENCH_STAMP)
	$(PY) benchmarks/run_all.py --out $(OUT)/bench/results.json

# the paper's first experiment; FIGURES=docs/figures is what publish-figures passes
FIGURES ?= $(OUT)/figures
figures: $(STAMP)
	mkdir -p $(FIGURES) $(OUT)/maps
	for s in $(STATIC_SCENARIOS); do \
	  $(VENV)/bin/ccd-server build-map --config configs/$$s.toml --rounds 20 \
	    --out $(OUT)/maps/$$s.npz --png $(FIGURES)/$$s.png || exit 1; \
	done

publish-figures: $(STAMP)
	$(MAKE) figures FIGURES=docs/figures
	$(PY) -m ccd_server.tools.demo --config configs/paper_dynamic.toml --out docs/figures

publish-bench: $(BENCH_STAMP)
	$(PY) benchmarks/run_all.py --out benchmarks/results.json

# the chaos soak (issue 12): ~4 min of seeded faults on real processes; exit 0 only with 0 violations
SEED ?= 1
chaos: $(STAMP)
	$(PY) -m ccd_server.tools.chaos --config configs/paper_dynamic.toml --duration-s 180 --seed $(SEED) \
	  --robots 3 --out $(OUT)/chaos $(if $(TILES),--tiles $(TILES))

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache $(OUT)
