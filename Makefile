# The two commands a new user needs (README): `make sim` and `make test`. Both bootstrap first.
.PHONY: bootstrap sim test bench proto lock clean

VENV := .venv/bin

bootstrap:
	@bash scripts/bootstrap.sh

sim: bootstrap
	$(VENV)/woundscan scan --sim --config bench.toml --out scans/latest
	$(VENV)/woundscan analyze "$$(ls -td scans/latest/*/ | head -n 1)"

test: bootstrap
	$(VENV)/python -m pytest -q -p no:cacheprovider --durations=30

bench: bootstrap
	$(VENV)/python -m bench

proto: bootstrap
	$(VENV)/python -m woundscan.drivers.kinova.gen_proto

lock: bootstrap
	@bash scripts/lock.sh
	$(VENV)/python -m scripts.soup

clean:
	rm -rf .venv scans
