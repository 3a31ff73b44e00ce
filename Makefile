# piflow — the two commands a newcomer needs: `make run` and `make test`.
CARGO ?= cargo
VENV ?= .venv
PYTHON := $(VENV)/bin/python
OUT ?= out
PIFLOW := target/release/piflow

.PHONY: run test build setup venv check unit interop

## make run: a simulated squares flight on grass through the whole pipeline.
run: build
	$(PIFLOW) sim --trajectory squares --texture grass --duration 30 --out $(OUT)/squares-grass
	$(PIFLOW) eval $(OUT)/squares-grass --plot $(OUT)/squares-grass/eval.png

build:
	$(CARGO) build --release

## make test: install what the tests need, then run all of them.
test: setup check unit interop

setup: venv

venv: $(VENV)/.installed
$(VENV)/.installed: tests/interop/requirements.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet -r tests/interop/requirements.txt
	touch $@

check:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --all-targets -- -D warnings
	$(CARGO) build --lib --no-default-features

unit:
	$(CARGO) test --release

interop: build venv
	$(PYTHON) -m pytest -q tests/interop
