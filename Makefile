# The two commands of README.md: `make demo` and `make test`.
PY := .venv/bin/python
export HF_HUB_OFFLINE := 1
export MUJOCO_GL := egl

.PHONY: setup demo test bench
setup:
	bash scripts/setup.sh

demo: setup
	$(PY) examples/demo.py

test: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -q -n auto --dist loadfile  # one worker a core; a module's tests share its worker and fixtures

bench: setup
	$(PY) examples/bench_latency.py
