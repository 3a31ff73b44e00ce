#!/bin/sh
# Builds fully static piflowd binaries with Debian's cross Rust (rustc-web,
# libstd-rust-web-dev:<arch>) and cross linkers, into target/cross/, with the
# card's feature set: std and rpi (rppal for I2C, SPI and GPIO), no
# simulator. Each binary is checked to be statically linked and to contain
# no test doubles (nothing of piflow::sim: simulated rig, chip models,
# simulated video backend).
#   cross-build.sh TRIPLE...   (armv7-unknown-linux-gnueabihf, aarch64-unknown-linux-gnu)
set -eu

repo=$(cd "$(dirname "$0")/../.." && pwd)
cd "$repo"
: "${CARGO:=cargo}"
export RUSTC=/usr/bin/rustc
features=std,rpi

for triple in "$@"; do
    case "$triple" in
        armv7-unknown-linux-gnueabihf) tools=arm-linux-gnueabihf ;;
        aarch64-unknown-linux-gnu) tools=aarch64-linux-gnu ;;
        *) echo "cross-build: unsupported target $triple" >&2; exit 2 ;;
    esac
    upper=$(echo "$triple" | tr 'a-z-' 'A-Z_')
    env "CARGO_TARGET_${upper}_LINKER=$tools-gcc" \
        "CARGO_TARGET_${upper}_RUSTFLAGS=-C target-feature=+crt-static" \
        "$CARGO" build --release --target "$triple" --target-dir target/cross \
        --bin piflowd --no-default-features --features "$features"
    binary="target/cross/$triple/release/piflowd"
    description=$(file -b "$binary")
    case "$description" in
        *"statically linked"*) echo "$binary: $description" ;;
        *) echo "cross-build: $binary is not statically linked: $description" >&2; exit 1 ;;
    esac
    # No test doubles: the symbol table (not stripped here; the image strips
    # its copy) has the daemon's own functions and nothing from piflow::sim.
    symbols=$(mktemp)
    "$tools-nm" -C "$binary" > "$symbols"
    if ! grep -q 'piflow::app::daemon::' "$symbols"; then
        echo "cross-build: $binary: no piflow symbols to check (stripped?)" >&2
        rm -f "$symbols"
        exit 1
    fi
    if grep -q 'piflow::sim::' "$symbols"; then
        echo "cross-build: $binary contains test doubles:" >&2
        grep 'piflow::sim::' "$symbols" | head -5 >&2
        rm -f "$symbols"
        exit 1
    fi
    rm -f "$symbols"
    echo "$binary: features $features, no test doubles (no piflow::sim symbols)"
done
