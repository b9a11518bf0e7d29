# Two commands do all the set-up:  `make demo`  and  `make test`.
# Each creates .venv when it is missing, installs the package (once: a stamp file
# remembers the install) and the system library open3d needs, then runs its job.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo test install system-deps clean

demo: $(STAMP)
	$(BIN)/posegraph-map demo

test: $(STAMP)
	$(BIN)/python -m pytest

install: $(STAMP)

$(STAMP): pyproject.toml
	@bash .ci/system-deps.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,ray]'  # ray: tests/test_executors.py (skips without it)
	@rm -f $(VENV)/.installed-*
	@touch $@

clean:
	rm -rf $(VENV) .cache
