# Revisit: two commands do all the set-up on a fresh machine.
#   make demo   full closed-loop rehearsal on the bundled scene -> out/demo
#   make test   the test suite
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
OUT     ?= out/demo

.PHONY: demo test bench sysdeps venv clean

sysdeps:
	@bash scripts/sysdeps.sh

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	@test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/revisit rehearse --config field_configs/demo.yaml --out $(OUT)

test: $(STAMP)
	$(VPY) -m pytest -q -m "not px4" tests

bench: $(STAMP)
	$(VPY) benchmarks/bench_prior.py
	$(VPY) benchmarks/bench_render.py
	$(VPY) benchmarks/bench_perception.py
	$(VPY) benchmarks/bench_rehearsal.py --quick

clean:
	rm -rf $(VENV) out .pytest_cache
