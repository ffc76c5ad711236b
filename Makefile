# The two commands that matter (see README): `make demo` and `make test`.
SCENARIO ?= services/sim/scenarios/soccer_field_changed.toml

.PHONY: setup demo test test-all bench

setup:
	./deploy/setup.sh

demo: setup
	.venv/bin/htp fly --scenario $(SCENARIO) --mode htp --pilot synthetic --report out/flight.json

test:
	HTP_BROWSER=1 ./deploy/setup.sh
	.venv/bin/python -m pytest -q

test-all:
	HTP_BROWSER=1 ./deploy/setup.sh
	.venv/bin/python -m pytest -q -m ''

bench: setup
	.venv/bin/htp bench planner
