# The README's two commands: `make demo` (set up + the main job) and `make test` (set up + tests).
.PHONY: setup demo test lint bench clean

DEMO_TASK ?= button-press-v3
DEMO_OUT  ?= outputs/demo/$(DEMO_TASK)

setup:
	@scripts/setup.sh

demo: setup
	.venv/bin/stdr-data convert metaworld --task $(DEMO_TASK) --episodes 5 --negatives 2 --out $(DEMO_OUT) --overwrite
	.venv/bin/stdr-data info $(DEMO_OUT)

test: setup
	.venv/bin/python -m pytest -q tests

lint: setup
	.venv/bin/ruff check .

bench: setup
	.venv/bin/python -m recipes.bench_convert

clean:
	rm -rf outputs .pytest_cache
