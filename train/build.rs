//! Puts the libtorch library directory that torch-sys found (the venv's
//! `torch/lib` with `LIBTORCH_USE_PYTORCH=1`) into the runtime search path
//! (rpath) of every binary, test and bench of this crate, so they run without
//! `LD_LIBRARY_PATH`.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
        if os == "linux" || os == "macos" {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
        }
    }
}
