# The two commands of the README: `make demo` (main job on the shipped defaults) and
# `make test`. Both run ./setup.sh first, which is quick when everything is installed.
.PHONY: setup demo test bench

setup:
	./setup.sh

demo: setup
	.venv/bin/hvc demo

test: setup
	.venv/bin/python -m pytest -q tests

bench: setup
	.venv/bin/hvc bench env
