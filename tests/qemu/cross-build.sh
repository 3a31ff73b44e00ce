#!/bin/sh
# Builds piflowd with Debian's cross Rust (rustc-web, libstd-rust-web-dev:<arch>)
# and cross linkers, without the simulator, and checks each binary: how it
# is linked, and that it contains no test doubles (nothing of piflow::sim:
# simulated rig, chip models, simulated video backend).
#   cross-build.sh TRIPLE...   fully static, features std,rpi (no camera), into
#                              target/cross/ (armv7-unknown-linux-gnueabihf,
#                              aarch64-unknown-linux-gnu)
#   cross-build.sh card        the card's piflowd: armv7, features std,rpi,mmal,
#                              linked dynamically against the Raspberry Pi
#                              userland, into target/cross-card/
# The userland libraries are shared-only, so the card's binary is the one
# dynamic build. Offline, it links against the project's fake libmmal
# (fakes/mmal) built for armv7 and presented under the userland's library
# names (target/cross-card/userland/): the fake itself as libmmal_core.so,
# and empty libraries with the other names. The binary's needed libraries
# are checked to be the userland's five plus the C library's.
set -eu

repo=$(cd "$(dirname "$0")/../.." && pwd)
cd "$repo"
: "${CARGO:=cargo}"
export RUSTC=/usr/bin/rustc

ARMV7=armv7-unknown-linux-gnueabihf
CARD_DIR=target/cross-card
USERLAND="mmal_core mmal_util mmal_vc_client vcos bcm_host"

# toolchain TRIPLE: the GNU tool prefix of a Rust target triple.
toolchain() {
    case "$1" in
        "$ARMV7") echo arm-linux-gnueabihf ;;
        aarch64-unknown-linux-gnu) echo aarch64-linux-gnu ;;
        *) echo "cross-build: unsupported target $1" >&2; exit 2 ;;
    esac
}

# upper TRIPLE: the triple as cargo's environment variables spell it.
upper() {
    echo "$1" | tr 'a-z-' 'A-Z_'
}

# check_no_test_doubles TOOLS BINARY: the symbol table (not stripped here;
# the image strips its copy) has the daemon's own functions and nothing
# from piflow::sim.
check_no_test_doubles() {
    symbols=$(mktemp)
    "$1-nm" -C "$2" > "$symbols"
    if ! grep -q 'piflow::app::daemon::' "$symbols"; then
        echo "cross-build: $2: no piflow symbols to check (stripped?)" >&2
        rm -f "$symbols"
        exit 1
    fi
    if grep -q 'piflow::sim::' "$symbols"; then
        echo "cross-build: $2 contains test doubles:" >&2
        grep 'piflow::sim::' "$symbols" | head -5 >&2
        rm -f "$symbols"
        exit 1
    fi
    rm -f "$symbols"
}

# static_build TRIPLE: piflowd with std,rpi, fully static.
static_build() {
    tools=$(toolchain "$1")
    features=std,rpi
    env "CARGO_TARGET_$(upper "$1")_LINKER=$tools-gcc" \
        "CARGO_TARGET_$(upper "$1")_RUSTFLAGS=-C target-feature=+crt-static" \
        "$CARGO" build --release --target "$1" --target-dir target/cross \
        --bin piflowd --no-default-features --features "$features"
    binary="target/cross/$1/release/piflowd"
    description=$(file -b "$binary")
    case "$description" in
        *"statically linked"*) echo "$binary: $description" ;;
        *) echo "cross-build: $binary is not statically linked: $description" >&2; exit 1 ;;
    esac
    check_no_test_doubles "$tools" "$binary"
    echo "$binary: features $features, no test doubles (no piflow::sim symbols)"
}

# fake_userland DIR: the fake libmmal for armv7 as libmmal_core.so (its
# soname too), and the other userland names as empty libraries.
fake_userland() {
    dir=$1
    env "CARGO_TARGET_$(upper "$ARMV7")_LINKER=arm-linux-gnueabihf-gcc" \
        "CARGO_TARGET_$(upper "$ARMV7")_RUSTFLAGS=-C link-arg=-Wl,-soname,libmmal_core.so" \
        "$CARGO" build --release --manifest-path fakes/mmal/Cargo.toml \
        --target "$ARMV7" --target-dir "$CARD_DIR/fake"
    rm -rf "$dir"
    mkdir -p "$dir"
    cp "$CARD_DIR/fake/$ARMV7/release/libfakemmal.so" "$dir/libmmal_core.so"
    for lib in $USERLAND; do
        [ "$lib" = mmal_core ] && continue
        arm-linux-gnueabihf-gcc -shared -nostdlib -x c /dev/null \
            -Wl,-soname,"lib$lib.so" -o "$dir/lib$lib.so"
    done
}

# needed BINARY: its DT_NEEDED entries, one a line, sorted.
needed() {
    readelf -d "$1" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p' | LC_ALL=C sort
}

# card_build: the card's piflowd, dynamic, against the fake userland.
card_build() {
    features=std,rpi,mmal
    userland="$repo/$CARD_DIR/userland"
    fake_userland "$userland"
    env "CARGO_TARGET_$(upper "$ARMV7")_LINKER=arm-linux-gnueabihf-gcc" \
        "PIFLOW_MMAL_LIB_DIR=$userland" \
        "$CARGO" build --release --target "$ARMV7" --target-dir "$CARD_DIR" \
        --bin piflowd --no-default-features --features "$features"
    binary="$CARD_DIR/$ARMV7/release/piflowd"
    description=$(file -b "$binary")
    case "$description" in
        *"dynamically linked, interpreter /lib/ld-linux-armhf.so.3"*) echo "$binary: $description" ;;
        *) echo "cross-build: $binary is not a dynamic armhf binary: $description" >&2; exit 1 ;;
    esac
    got=$(needed "$binary" | grep -v -e '^libc\.so' -e '^libm\.so' -e '^libgcc_s\.so' -e '^ld-linux' || true)
    want=$(for lib in $USERLAND; do echo "lib$lib.so"; done | LC_ALL=C sort)
    if [ "$got" != "$want" ]; then
        echo "cross-build: $binary needs, besides the C library:" $got "; expected:" $want >&2
        exit 1
    fi
    check_no_test_doubles arm-linux-gnueabihf "$binary"
    echo "$binary: features $features, needs" $(needed "$binary") "; no test doubles"
}

for what in "$@"; do
    case "$what" in
        card) card_build ;;
        *) static_build "$what" ;;
    esac
done
