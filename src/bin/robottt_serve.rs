//! `robottt-serve`: serves a RoboTTT policy over iceoryx2 shared memory and logs every
//! step to MCAP (DESIGN §6, docs/serve.md). `robottt-serve --help` lists the options.
#![allow(clippy::print_stdout, clippy::print_stderr)]

#[path = "../serve/mod.rs"]
mod serve;

use std::process::ExitCode;

use clap::Parser;

use serve::config::{Cli, ServeConfig};

fn main() -> ExitCode {
    let cli = Cli::parse();
    let cfg = match ServeConfig::from_cli(&cli) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("robottt-serve: {e}");
            return ExitCode::from(2);
        }
    };
    let mut report = |line: &str| eprintln!("robottt-serve: {line}");
    match serve::run::serve(&cfg, &mut report) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("robottt-serve: error: {e}");
            ExitCode::FAILURE
        }
    }
}
