# The two commands of the README. Each builds its own virtual environment on first use.
PY ?= python3
VENV := .venv
SERVE_VENV := .venv-serve
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: test serve lint format bench clean

$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q -e '.[serve,train,dev]'
	touch $@

$(SERVE_VENV)/.installed: pyproject.toml
	$(PY) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/pip install -q -e '.[serve]'
	touch $@

test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/python -m pytest -q

serve: $(SERVE_VENV)/.installed
	$(SERVE_VENV)/bin/calidet serve --host $(HOST) --port $(PORT)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

format: $(VENV)/.installed
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(VENV)/.installed
	$(VENV)/bin/python benchmarks/bench_bev_sim.py

clean:
	rm -rf $(VENV) $(SERVE_VENV) .pytest_cache .ruff_cache
