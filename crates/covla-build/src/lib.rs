//! Called from the `build.rs` of every crate whose binaries or tests link libtorch (each must
//! depend on `torch-sys` directly, so that its `links = "tch"` metadata reaches the script).

use std::path::Path;

/// Makes binaries and tests find libtorch without `LD_LIBRARY_PATH`, and keeps CUDA visible.
pub fn link_libtorch() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=DEP_TCH_LIBTORCH_LIB is unset: binaries will need LD_LIBRARY_PATH");
        return;
    };
    // An absolute rpath: the lib dir is the pip-installed torch's, which does not move with us.
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    // The linker's as-needed rule drops libtorch_cuda.so (nothing references its symbols
    // directly), and without it libtorch never registers the CUDA backend.
    if Path::new(&lib).join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
