# The two commands a new user types: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CHROMIUM ?= /usr/bin/chromium

.PHONY: run test test-fast lint install chromium postgresql proxy clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The browser tests drive Debian's Chromium (Playwright's own download does not work here).
chromium:
	@if [ ! -x $(CHROMIUM) ]; then \
	  echo "installing Debian's chromium for the browser tests"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium; \
	fi

# The shared store's tests start throwaway clusters of Debian's PostgreSQL server.
postgresql:
	@if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
	  echo "installing Debian's postgresql for the shared store's tests"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq postgresql; \
	fi

# The several-workers tests put Debian's nginx in front of the workers (their own config, on
# a free port; the package's own service is stopped and disabled: it would listen on :80).
proxy:
	@if [ ! -x /usr/sbin/nginx ] || [ ! -x /usr/bin/openssl ]; then \
	  echo "installing Debian's nginx-light (and openssl, for its TLS test) for the several-workers tests"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq nginx-light openssl; \
	  $$SUDO systemctl disable --now nginx >/dev/null 2>&1 || $$SUDO service nginx stop >/dev/null 2>&1 || true; \
	fi

run: $(STAMP)
	$(BIN)/lisc serve --db data/lisc.db

# Every test, in three passes: the fast layer (no server process, no browser) on one worker
# more than the machine has cores (a sixth of its test time waits: a PostgreSQL cluster's
# start, leases expiring, sockets; the extra worker computes meanwhile: on 2 cores, paired
# runs took 192 and 192 s on two workers, 174 and 182 s on three);
# the e2e tests (real servers, Chromium) on two workers, whole modules at a time (they wait
# on real time far more than they compute: 0.5 of a core on average); then, one at a time,
# the e2e tests marked `alone`, whose figures are real-time ones (a bystander's missed
# ticks, the scheduler's drift, a reply's or an exit's time) and must not share the cores
# with other tests; a module's other tests run in the parallel pass. (Three workers for
# that pass were slower: Chromium's software rendering fills the cores.) Modules go out
# slowest first (tests/conftest.py). Every pass always runs; the exit status fails if any
# did.
FAST := -m 'not e2e' -n $(shell echo $$(( $$(nproc) + 1 ))) --dist loadscope --no-loadscope-reorder
E2E := -m 'e2e and not alone' -n 2 --dist loadscope --no-loadscope-reorder
ALONE := -m 'e2e and alone'

test: $(STAMP) chromium postgresql proxy
	@rc=0; \
	$(BIN)/python -m pytest $(FAST) || rc=$$?; \
	$(BIN)/python -m pytest $(E2E) || rc=$$?; \
	$(BIN)/python -m pytest $(ALONE) || rc=$$?; \
	exit $$rc

test-fast: $(STAMP) postgresql proxy
	$(BIN)/python -m pytest $(FAST)

# pyflakes and a few pycodestyle/bugbear rules (pyproject.toml [tool.ruff]); run by .ci/run
lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache
