#!/bin/sh
# Builds fully static piflowd binaries with Debian's cross Rust (rustc-web,
# libstd-rust-web-dev:<arch>) and cross linkers, into target/cross/.
#   cross-build.sh TRIPLE...   (armv7-unknown-linux-gnueabihf, aarch64-unknown-linux-gnu)
set -eu

repo=$(cd "$(dirname "$0")/../.." && pwd)
cd "$repo"
: "${CARGO:=cargo}"
export RUSTC=/usr/bin/rustc

for triple in "$@"; do
    case "$triple" in
        armv7-unknown-linux-gnueabihf) linker=arm-linux-gnueabihf-gcc ;;
        aarch64-unknown-linux-gnu) linker=aarch64-linux-gnu-gcc ;;
        *) echo "cross-build: unsupported target $triple" >&2; exit 2 ;;
    esac
    upper=$(echo "$triple" | tr 'a-z-' 'A-Z_')
    env "CARGO_TARGET_${upper}_LINKER=$linker" \
        "CARGO_TARGET_${upper}_RUSTFLAGS=-C target-feature=+crt-static" \
        "$CARGO" build --release --target "$triple" --target-dir target/cross \
        --bin piflowd --no-default-features --features std
    binary="target/cross/$triple/release/piflowd"
    description=$(file -b "$binary")
    case "$description" in
        *"statically linked"*) echo "$binary: $description" ;;
        *) echo "cross-build: $binary is not statically linked: $description" >&2; exit 1 ;;
    esac
done
