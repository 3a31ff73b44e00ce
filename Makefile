# piflow — the two commands a newcomer needs: `make run` and `make test`.
CARGO ?= cargo
VENV ?= .venv
PYTHON := $(VENV)/bin/python
OUT ?= out
PIFLOW := target/release/piflow

.PHONY: run test build setup venv check unit interop sitl-test mmal-test cross image qemu-image qemu qemu-test \
	fuzz fuzz-smoke fuzz-setup

## make run: a simulated squares flight on grass through the whole pipeline.
run: build
	$(PIFLOW) sim --trajectory squares --texture grass --duration 30 --out $(OUT)/squares-grass
	$(PIFLOW) eval $(OUT)/squares-grass --plot $(OUT)/squares-grass/eval.png

build:
	$(CARGO) build --release

## make test: install what the tests need, then run all of them.
test: setup check unit mmal-test interop qemu-test

setup: venv
	tests/qemu/install-deps.sh host

venv: $(VENV)/.installed
$(VENV)/.installed: tests/interop/requirements.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet -r tests/interop/requirements.txt
	touch $@

## make check: formatting, and clippy on every feature set that ships: the
## host (default, with the simulator), the card (std,rpi; std alone is the
## card without hardware access; std,rpi,mmal with the camera, checked, not
## linked: the userland libraries exist for armv7 only), generic Linux
## boards (std,linux-hal) and the no_std core. The fuzz crate's target
## bodies (fuzz/src/lib.rs) are checked with the tests that include them;
## its own build is not (an instrumented build of its own, minutes: `make
## fuzz-smoke`).
check:
	$(CARGO) fmt --all -- --check
	$(CARGO) fmt --manifest-path fuzz/Cargo.toml -- --check
	$(CARGO) clippy --all-targets -- -D warnings
	$(CARGO) clippy --all-targets --no-default-features --features std -- -D warnings
	$(CARGO) clippy --all-targets --no-default-features --features std,rpi -- -D warnings
	$(CARGO) clippy --all-targets --no-default-features --features std,rpi,mmal -- -D warnings
	$(CARGO) clippy --all-targets --no-default-features --features std,linux-hal -- -D warnings
	$(CARGO) clippy --lib --no-default-features -- -D warnings

## make unit: every Rust test; tests/fuzz_corpus.rs among them replays the
## committed fuzz corpora through the fuzz targets' checks (a second or so).
## Then the library's own tests once more in a debug build, where integer
## overflow panics instead of wrapping (about 3 min, most of it building).
unit:
	$(CARGO) test --release
	$(CARGO) test --lib

interop: build venv
	$(PYTHON) -m pytest -q tests/interop

## make sitl-test: piflowd against the ArduCopter and PX4 SITL binaries of
## ../shared/sitl/ (or ARDUPILOT_SITL=path, PX4_SITL=path), with the figures
## printed; skipped when they are missing. Part of `make interop` too.
SITL_TESTS := tests/interop/test_sitl_ardupilot.py tests/interop/test_sitl_px4.py
sitl-test: build venv
	$(PYTHON) -m pytest -q -s $(SITL_TESTS)

## make mmal-test: the MMAL camera backend linked against the fake libmmal
## (fakes/mmal) on the host, and the card's piflow.toml with the camera
## built in; part of `make test` (about 60 s: the crate is rebuilt with the
## feature, the tests run about 11 s).
FAKE_MMAL := $(CURDIR)/fakes/mmal/target/release
mmal-test:
	cd fakes/mmal && $(CARGO) build --release --target-dir target
	PIFLOW_MMAL_LIB_DIR=$(FAKE_MMAL) PIFLOW_MMAL_LIBS=fakemmal LD_LIBRARY_PATH=$(FAKE_MMAL) \
		$(CARGO) test --release --features mmal --test mmal_fake --test board_config

## The SD image (see the README's "The SD-card image").
CROSS_TARGETS := armv7-unknown-linux-gnueabihf aarch64-unknown-linux-gnu
## The card's piflowd (armv7, with the camera: dynamic, against the fake
## userland offline; `cross-build.sh card`).
PIFLOWD_CARD := target/cross-card/armv7-unknown-linux-gnueabihf/release/piflowd
QEMU_IMAGES := target/qemu/images
BUILDROOT_OUT ?= $(CURDIR)/build/buildroot

## make cross: the card's piflowd (armv7 with the camera, dynamic) and the
## static ones without the camera (armv7, aarch64).
cross:
	tests/qemu/install-deps.sh cross
	CARGO=$(CARGO) tests/qemu/cross-build.sh card $(CROSS_TARGETS)

## make image BUILDROOT=/path/to/buildroot-2025.11.x: production piflow-rpi3.img.
image:
	@if [ -z "$(BUILDROOT)" ] || [ ! -f "$(BUILDROOT)/Makefile" ]; then \
		echo "make image: BUILDROOT must name a Buildroot 2025.11.x source tree," \
		     "e.g. make image BUILDROOT=~/buildroot-2025.11.1 (the build downloads sources: it needs internet)" >&2; \
		exit 1; fi
	$(MAKE) -C "$(BUILDROOT)" O="$(BUILDROOT_OUT)" BR2_EXTERNAL="$(CURDIR)/buildroot" piflow_rpi3_defconfig
	$(MAKE) -C "$(BUILDROOT_OUT)"
	cp "$(BUILDROOT_OUT)/images/piflow-rpi3.img" piflow-rpi3.img
	@echo "piflow-rpi3.img: write it to an SD card (see README)"

## make qemu-image: the same layout for QEMU's raspi3b, from Debian parts.
QEMU_DATASET := target/qemu/dataset
qemu-image: build
	tests/qemu/install-deps.sh qemu
	CARGO=$(CARGO) tests/qemu/cross-build.sh card
	@test -f $(QEMU_DATASET)/meta.json || \
		$(PIFLOW) sim --trajectory squares --texture grass --duration 20 --out $(QEMU_DATASET)
	tests/qemu/build-image.sh $(PIFLOWD_CARD) $(QEMU_DATASET)

## make qemu: boot the emulated board interactively (Ctrl-A X quits).
qemu: qemu-image
	tests/qemu/run.sh $(QEMU_IMAGES)

## make qemu-test: boot tests on the emulated board (pymavlink on the UART),
## the production configuration (camera through the fake libmmal) among
## them; about 10 min of tests, 150 s of which the healthy-sensor run
## (PIFLOW_HEALTHY_S) that also spans 19 watchdog timeouts, and about 80 s
## the V4L2 source against the kernel's vivid driver (two boots).
qemu-test: qemu-image venv
	$(PYTHON) -m pytest -q tests/qemu

## Fuzzing (see the README's "Fuzzing"): cargo-fuzz (libFuzzer) on the
## stable toolchain, RUSTC_BOOTSTRAP=1 letting it pass the coverage flags.
## cargo-fuzz is installed once into target/tools (pinned, --locked).
FUZZ_TARGETS := mavlink_in sonar imv config params_store dataset h264
CARGO_FUZZ_VERSION := 0.13.2
FUZZ_TOOLS := $(CURDIR)/target/tools
FUZZ_ENV := PATH="$(FUZZ_TOOLS)/bin:$$PATH" RUSTC_BOOTSTRAP=1
## make fuzz: the campaign, FUZZ_RUNS executions per target, one target at a
## time at nice 19; prints the README's table and leaves the minimised
## corpora in fuzz/corpus (FUZZ=target... to pick targets).
FUZZ_RUNS ?= 10000000
FUZZ ?= $(FUZZ_TARGETS)
## make fuzz-smoke: each target for FUZZ_SMOKE_SECONDS from its corpus (new
## finds go to a scratch directory), after replaying the whole corpus.
FUZZ_SMOKE_SECONDS ?= 10
FUZZ_BIN := fuzz/target/x86_64-unknown-linux-gnu/release

fuzz-setup: $(FUZZ_TOOLS)/bin/cargo-fuzz
$(FUZZ_TOOLS)/bin/cargo-fuzz:
	$(CARGO) install cargo-fuzz --version $(CARGO_FUZZ_VERSION) --locked --root $(FUZZ_TOOLS)

fuzz: fuzz-setup
	$(FUZZ_ENV) fuzz/campaign.sh $(FUZZ_RUNS) $(FUZZ)

fuzz-smoke: fuzz-setup
	$(FUZZ_ENV) cargo fuzz build -s none
	@for t in $(FUZZ_TARGETS); do \
		scratch=target/fuzz-smoke/$$t; rm -rf $$scratch; mkdir -p $$scratch fuzz/artifacts/$$t; \
		for pass in "-runs=0" "-max_total_time=$(FUZZ_SMOKE_SECONDS)"; do \
			$(FUZZ_BIN)/$$t $$pass -artifact_prefix=fuzz/artifacts/$$t/ $$scratch fuzz/corpus/$$t \
				>$$scratch.log 2>&1 || { cat $$scratch.log; exit 1; }; \
			echo "fuzz-smoke $$t $$pass: $$(grep -E '^#[0-9]+' $$scratch.log | tail -n 1)"; \
		done; \
	done
