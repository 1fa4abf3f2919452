# EM3D: `make demo` runs the built-in demo, `make test` the tests (all but those marked slow; the quick
# benchmark suite, CI's accuracy gate, is among them), `make test-all` every test; all set everything up first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= demo_out

.PHONY: setup demo test test-all bench clean

setup: $(STAMP)

# Idempotent: the venv is made once, reinstalled when pyproject.toml changes. Where we run as root and no
# libLLVM >= 16 is present (Debian 12 ships 15), Debian's libllvm19 is installed for drjit's LLVM backend
# (any one of the library name patterns matching is enough).
$(STAMP): pyproject.toml
	@if ! { for p in '/usr/lib/*/libLLVM-1[6-9]*.so*' '/usr/lib/*/libLLVM-[2-9][0-9]*.so*' '/usr/lib/*/libLLVM.so.1[6-9]*' \
	        '/usr/lib/*/libLLVM.so.[2-9][0-9]*' '/usr/lib/libLLVM-1[6-9]*.so*'; do compgen -G "$$p"; done | grep -q .; }; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "setup: installing libllvm19 for drjit's LLVM backend"; \
	    (apt-get install -y -qq libllvm19 >/dev/null 2>&1 || (apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null)) \
	      || echo "setup: WARNING: libllvm19 could not be installed; Mitsuba falls back to a slow scalar variant"; \
	  else echo "setup: WARNING: no libLLVM >= 16 found and not root; Mitsuba falls back to a slow scalar variant"; fi; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[sim,dist,dev]'
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/em3d demo --out $(OUT) --force

test: setup
	$(PY) -m pytest -q -m "not slow"

test-all: setup
	$(PY) -m pytest -q

# every area of benchmark/speed/ (one alone: python -m benchmark.speed.AREA, e.g. reconstruct), then the
# generalization suite (randomized scenes nothing was tuned on; gated on its median and 90th percentile)
# and its second seed set (reported, never tuned on); reports in $(BENCH_OUT)/
BENCH_OUT ?= bench_out
bench: setup
	$(PY) -m benchmark.speed
	$(PY) -m benchmark.cue_efficiency --out $(BENCH_OUT)/cue_efficiency.json --force
	$(PY) -m studies.cue_bounds --out $(BENCH_OUT)/cue_bounds --force
	$(VENV)/bin/em3d bench --suite generalization --out $(BENCH_OUT)/generalization --jobs 2 --force
	$(VENV)/bin/em3d bench --suite generalization-holdout --out $(BENCH_OUT)/generalization-holdout --jobs 2 --force

clean:
	rm -rf $(VENV) demo_out bench_out .pytest_cache
