//! Links the Raspberry Pi userland libraries for the `mmal` feature.
//!
//! rpi-userland ships them as shared libraries only, so the link is
//! dynamic. Every library of the list is recorded as needed (DT_NEEDED)
//! whether or not the binary takes a symbol from it (`--no-as-needed`,
//! which rustc otherwise turns on): some do their part by being loaded
//! (libmmal_vc_client registers the `vc.*` components then), and the
//! binary's needed libraries are then exactly this list, whatever library
//! each symbol comes from, on the card as with a stand-in library.
//! `PIFLOW_MMAL_LIB_DIR` adds a search directory (a sysroot's `/usr/lib`,
//! or a stand-in library for tests); `PIFLOW_MMAL_LIBS` replaces the
//! comma-separated list of libraries.

use std::env;

/// The libraries MMAL's camera path needs, in link order.
const USERLAND: &str = "mmal_core,mmal_util,mmal_vc_client,vcos,bcm_host";

fn main() {
    println!("cargo:rerun-if-env-changed=PIFLOW_MMAL_LIB_DIR");
    println!("cargo:rerun-if-env-changed=PIFLOW_MMAL_LIBS");
    if env::var_os("CARGO_FEATURE_MMAL").is_none() {
        return;
    }
    if let Ok(dir) = env::var("PIFLOW_MMAL_LIB_DIR") {
        println!("cargo:rustc-link-search=native={dir}");
    }
    let libs = env::var("PIFLOW_MMAL_LIBS").unwrap_or_else(|_| USERLAND.into());
    let flags: String = libs
        .split(',')
        .filter(|l| !l.is_empty())
        .map(|lib| format!(",-l{lib}"))
        .collect();
    // After the objects on the linker's command line, which is where
    // shared libraries may come.
    println!("cargo:rustc-link-arg=-Wl,--push-state,--no-as-needed{flags},--pop-state");
}
