//! `robottt-serve`: serves a RoboTTT policy over iceoryx2 shared memory and logs every
//! step to MCAP (docs/serve.md). The daemon is the `robottt_serve` library; this is its
//! command line. `robottt-serve --help` lists the options.
#![allow(clippy::print_stderr)]

use std::process::ExitCode;

use clap::Parser;
use robottt_serve::config::{Cli, ServeConfig};

/// jemalloc, not glibc's malloc: a long episode's log keeps the daemon's memory flat
/// with it (docs/reliability.md, "Soak").
#[global_allocator]
static ALLOC: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

fn main() -> ExitCode {
    let cli = Cli::parse();
    let cfg = match ServeConfig::from_cli(&cli) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("robottt-serve: {e}");
            return ExitCode::from(2);
        }
    };
    let report: robottt_serve::run::Report =
        std::sync::Arc::new(|line: &str| eprintln!("robottt-serve: {line}"));
    match robottt_serve::run::serve(&cfg, &report) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("robottt-serve: error: {e}");
            ExitCode::FAILURE
        }
    }
}
