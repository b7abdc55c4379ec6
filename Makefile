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

demo: $(STAMP)
	$(VENV)/bin/corral swarm scenarios/paper.toml --clock lockstep --out $(DEMO_OUT) --report
	@echo "report: $(DEMO_OUT)/report.html"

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
