# Corral: two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_OUT ?= out/demo

.PHONY: demo test check lint typecheck bench clean sysdeps

# Debian packages the multi-host tests use (network namespaces, packet loss, certificates)
# and the report's browser test (headless Chromium and its WebDriver); installed when
# missing and we may (CI runs as root); otherwise those tests skip.
SYSDEPS := nftables iproute2 openssl chromium chromium-driver

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The paper's system (its plants, gains, observers, variable coupling and event trigger)
# on its graph G1 without switching, as 7 processes over Zenoh: the followers end inside
# the leaders' hull. The paper's own case, G1 -> G2 -> G3 every second, is one more
# command, and its verdict says why it is not contained (docs/paper.md, section 9).
demo: $(STAMP)
	$(VENV)/bin/corral swarm scenarios/paper.toml --set topology.switching=fixed --out $(DEMO_OUT) --report
	@echo
	@echo "The paper's own case, its graphs switching every second (the plants cannot follow;"
	@echo "the verdict says so and why):"
	@echo "  $(VENV)/bin/corral swarm scenarios/paper.toml --out out/paper-switching --report"
	@echo
	@echo "report: $(DEMO_OUT)/report.html"
	@$(PY) -c "import json, sys; print('verdict:', json.load(open(sys.argv[1]))['verdict']['line'])" $(DEMO_OUT)/summary.json

sysdeps:
	@missing=""; for c in nft ip openssl chromium chromedriver; do command -v $$c >/dev/null || missing=1; done; \
	if [ -n "$$missing" ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(SYSDEPS); fi

test: $(STAMP) sysdeps
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check agent bridge corral sim_plant tests bench

typecheck: $(STAMP)
	$(VENV)/bin/mypy

check: lint typecheck test


bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,solvers]'
	$(PY) -m bench

clean:
	rm -rf $(VENV) out
