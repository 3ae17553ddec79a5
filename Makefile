# Two set-up commands (see README): `make demo` and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
DEVSTAMP= $(VENV)/.installed-dev
DURATION ?= 60

.PHONY: demo test bench soak clean install-service

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml setup.py fusion/_navcore.c | $(PY)
	$(PY) -m pip install --quiet -e .
	touch $@

$(DEVSTAMP): pyproject.toml setup.py fusion/_navcore.c | $(PY)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@ $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/companion demo --duration $(DURATION) --endpoint udpout:127.0.0.1:14550 --log-dir ./logs

# The suite is mostly real-time daemon runs that sleep: three workers (one test file each,
# so a module's daemon fixture runs once) overlap the waiting on the 2-core CI machine
# (fresh clone, 2026-12-17: 607 s of pytest with two workers, 434 s with three).
test: $(DEVSTAMP)
	$(PY) -m pytest -q --durations=25 -n 3 --dist loadfile

# Speed, latency and accuracy benchmarks beside their peers (imufusion, ahrs, VQF): one
# table, JSON in benchmarks/results/latest.json. Not part of `make test`.
bench: $(DEVSTAMP)
	$(PY) -m pip install --quiet -e '.[dev,bench]'
	env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE $(PY) -m benchmarks.run_all

# Accelerated-time soak of the whole pipeline (fake clock): memory, fds, covariance, resets.
# ~45 min for 24 simulated hours at 100 Hz on this machine. Not part of `make test`.
SOAK_HOURS    ?= 24
SOAK_IMU_RATE ?= 100
SOAK_PROFILE  ?= robust
soak: $(STAMP)
	$(PY) -m benchmarks.soak --hours $(SOAK_HOURS) --imu-rate $(SOAK_IMU_RATE) --profile $(SOAK_PROFILE) --out benchmarks/results/soak-$(SOAK_PROFILE).jsonl

clean:
	rm -rf $(VENV) logs .pytest_cache

# On the vehicle (as root): a venv under /opt, the unit, the service user, an example config.
PREFIX ?= /opt/gps-ins-companion
install-service:
	$(PYTHON) -m venv $(PREFIX)
	$(PREFIX)/bin/pip install --quiet .
	install -D -m 0644 systemd/gps-ins-companion.service /etc/systemd/system/gps-ins-companion.service
	install -D -m 0644 systemd/gps-ins-companion.sysusers /usr/lib/sysusers.d/gps-ins-companion.conf
	test -e /etc/gps-ins-companion/config.toml || install -D -m 0640 systemd/config.example.toml /etc/gps-ins-companion/config.toml
	systemd-sysusers /usr/lib/sysusers.d/gps-ins-companion.conf
	systemctl daemon-reload
	@echo "edit /etc/gps-ins-companion/config.toml, then: systemctl enable --now gps-ins-companion"
