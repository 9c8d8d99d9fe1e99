//! Finds libmujoco (MUJOCO_DIR, else the pinned wheel fetched with pip into
//! `target/mujoco/<version>`), links it and sets an rpath for this crate's own tests. Crates that
//! link binaries or tests against fact-mujoco add the rpath from `DEP_MUJOCO_LIB_DIR` in their own
//! build script (cargo passes link arguments only to the package that prints them).

#[path = "locate.rs"]
mod locate;

use std::path::{Path, PathBuf};

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=locate.rs");
    println!("cargo:rerun-if-env-changed=MUJOCO_DIR");
    println!("cargo:rerun-if-env-changed=PYTHON");
    match find() {
        Ok(dir) => {
            println!("cargo:rustc-link-search=native={}", dir.display());
            println!(
                "cargo:rustc-link-lib=dylib:+verbatim={}",
                locate::lib_name()
            );
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
            // Read by dependents as DEP_MUJOCO_LIB_DIR.
            println!("cargo:lib_dir={}", dir.display());
        }
        Err(msg) => {
            eprintln!("error: fact-mujoco: {msg}");
            std::process::exit(1);
        }
    }
}

fn find() -> Result<PathBuf, String> {
    if let Some(dir) = std::env::var_os("MUJOCO_DIR") {
        return locate::from_dir(Path::new(&dir));
    }
    let out = PathBuf::from(std::env::var("OUT_DIR").map_err(|e| format!("OUT_DIR: {e}"))?);
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".to_string());
    locate::fetch(&python, &arch, &cache_dir(&out).join(locate::VERSION))
}

/// `target/mujoco`: the ancestor of OUT_DIR (`target/<profile>/build/<pkg>/out`) above `build`,
/// so debug and release builds share one download.
fn cache_dir(out: &Path) -> PathBuf {
    out.ancestors()
        .find(|p| p.file_name().is_some_and(|n| n == "build"))
        .and_then(|b| b.parent())
        .and_then(|profile| profile.parent())
        .map(|t| t.join("mujoco"))
        .unwrap_or_else(|| out.join("mujoco"))
}
