.PHONY: demo test bench lint

# The demo: simulate the default scenario and run every stage that exists; prints where outputs are.
demo:
	bash scripts/bootstrap.sh
	.venv/bin/lidar-fg demo --out demo_out

# The test suite (installs the dev extra first).
test:
	bash scripts/bootstrap.sh --dev
	.venv/bin/python -m pytest -q -n 2 --dist loadgroup

bench:
	bash scripts/bootstrap.sh
	.venv/bin/lidar-fg bench --out bench_out

lint:
	bash scripts/bootstrap.sh --dev
	.venv/bin/ruff check .
