# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench venv clean figures

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m ccd_server.tools.demo --config configs/paper_dynamic.toml --out docs/figures

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	$(PY) benchmarks/run_all.py --out benchmarks/results.json

figures: $(STAMP)
	$(VENV)/bin/ccd-server build-map --config configs/paper_static.toml --rounds 20 --out /tmp/paper_static.npz --png docs/figures/paper_static.png
	$(VENV)/bin/ccd-server build-map --config configs/paper_static_literal.toml --rounds 20 --out /tmp/paper_static_literal.npz --png docs/figures/paper_static_literal.png

clean:
	rm -rf $(VENV) .pytest_cache
