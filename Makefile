# Set-up and entry points. `make demo` and `make test` work on a fresh machine.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-slow bench doctor clean

$(STAMP): pyproject.toml
	@# Mitsuba's LLVM variants need LLVM >= 19 (Debian's libllvm19); install it when root and missing.
	@if ! ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19\|libLLVM-19'; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    (apt-get install -y -qq libllvm19 >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq libllvm19)) \
	      || echo "warning: could not install libllvm19; Mitsuba will fall back to scalar_rgb"; \
	  else echo "note: libllvm19 missing and not root; Mitsuba will fall back to scalar_rgb"; fi; \
	fi
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m facejax demo

# Two worker processes (pytest-xdist), one test file each at a time: most of the suite is
# single-threaded XLA compilation, so the two cores halve the wall time that one process takes.
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=15

test-slow: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile -m slow

bench: $(STAMP)
	$(PY) -m benchmarks all

doctor: $(STAMP)
	$(PY) -m facejax doctor

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
