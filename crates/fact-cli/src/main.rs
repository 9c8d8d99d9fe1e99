//! `fact`: train, evaluate and serve force-aware flow-matching policies (see the README).

mod args;
mod bench;
mod commands;
mod eval;
mod localise;
mod necessity;
mod probe;
mod serve;
mod sim;

use std::process::ExitCode;

use clap::Parser;

/// Keep freed memory in the process instead of returning it to the kernel after every large
/// tensor: burn allocates and frees multi-megabyte buffers each training step, and glibc's
/// defaults turned that into mmap/munmap and page-fault churn (measured on FACT training: 6.3 s
/// of 12.9 s was system time; with these settings 0.5 s of 8.7 s).
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any other thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

/// Die quietly on a closed pipe (`fact sample | head`) like other command-line tools, instead
/// of panicking in `println!`.
fn default_sigpipe() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: restores the default disposition of one signal before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    tune_allocator();
    default_sigpipe();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        // Colour codes only on a terminal: a long bench's log file stays plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match commands::run(commands::Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
