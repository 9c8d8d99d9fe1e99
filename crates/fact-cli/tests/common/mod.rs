//! Helpers shared by the CLI tests.

use std::path::Path;
use std::process::Command;

/// Run `fact` with `args`: success, stdout, stderr.
pub fn fact(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_fact"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("fact runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// Whether `p` is a non-trivial PNG file.
#[allow(dead_code)]
pub fn is_png(p: &Path) -> bool {
    std::fs::read(p)
        .map(|b| b.starts_with(b"\x89PNG\r\n\x1a\n") && b.len() > 1000)
        .unwrap_or(false)
}
