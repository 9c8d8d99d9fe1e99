//! Sets the rpath to libmujoco for this crate's tests (cargo passes fact-mujoco's link arguments
//! to fact-mujoco's own targets only), and records the git commit the crate (and so the `fact`
//! binary) is built from (`FACT_BUILD_COMMIT`, `FACT_BUILD_DIRTY`), which a bench folder's
//! provenance names: the checkout a binary later runs in may be at another commit.
use std::path::Path;
use std::process::Command;

fn git(root: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(root)
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    if let Ok(dir) = std::env::var("DEP_MUJOCO_LIB_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    let manifest = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default();
    let root = Path::new(&manifest).join("../..");
    let commit = git(&root, &["rev-parse", "HEAD"]).unwrap_or_default();
    let dirty = git(&root, &["status", "--porcelain", "--untracked-files=no"])
        .map(|s| !s.is_empty())
        .unwrap_or(false);
    println!("cargo:rustc-env=FACT_BUILD_COMMIT={commit}");
    println!("cargo:rustc-env=FACT_BUILD_DIRTY={dirty}");
    // Rerun when a commit is made or checked out, or any source changes (directories are
    // scanned whole).
    for p in [
        ".git/HEAD",
        ".git/index",
        "crates",
        "configs",
        "Cargo.toml",
        "Cargo.lock",
    ] {
        let path = root.join(p);
        if path.exists() {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
    println!("cargo:rerun-if-env-changed=DEP_MUJOCO_LIB_DIR");
}
