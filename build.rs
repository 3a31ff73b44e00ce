//! Links the Raspberry Pi userland libraries for the `mmal` feature.
//!
//! rpi-userland ships them as shared libraries only, so the link is
//! dynamic. `PIFLOW_MMAL_LIB_DIR` adds a search directory (a sysroot's
//! `/usr/lib`, or a stand-in library for tests); `PIFLOW_MMAL_LIBS`
//! replaces the comma-separated list of libraries.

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
    for lib in libs.split(',').filter(|l| !l.is_empty()) {
        println!("cargo:rustc-link-lib=dylib={lib}");
    }
}
