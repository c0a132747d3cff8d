//! `robottt-fuzz`: runs the fuzz campaigns (docs/reliability.md, "Fuzzing").
//!
//! ```text
//! robottt-fuzz run [--target T]... [--cases N] [--seconds S] [--seed K] [--out DIR]
//! robottt-fuzz repro --target T FILE
//! robottt-fuzz list
//! ```

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use robottt_fuzz::alloc::BoundedAlloc;
use robottt_fuzz::engine::{self, Options};
use robottt_fuzz::targets;

#[global_allocator]
static ALLOC: BoundedAlloc = BoundedAlloc;

/// Structure-aware mutation fuzzing of the engine's decoders.
#[derive(Debug, Parser)]
#[command(name = "robottt-fuzz", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Runs campaigns, one target after the other; exits 1 if any case failed.
    Run {
        /// Targets (default: all, in `list` order).
        #[arg(long = "target")]
        targets: Vec<String>,
        /// Cases per target.
        #[arg(long, default_value_t = 1_000_000)]
        cases: u64,
        /// Seconds per target (whichever of cases and seconds comes first).
        #[arg(long, default_value_t = 600.0)]
        seconds: f64,
        /// Campaign seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Per-case time limit, seconds (a case over it is a hang).
        #[arg(long, default_value_t = 5.0)]
        case_limit: f64,
        /// Largest single allocation of a case, MiB (live growth: twice it).
        #[arg(long, default_value_t = 288)]
        alloc_mib: usize,
        /// Folder of failing cases.
        #[arg(long, default_value = "target/fuzz")]
        out: PathBuf,
        /// Markdown table rows are appended to this file.
        #[arg(long)]
        table: Option<PathBuf>,
    },
    /// Runs one saved case and prints its outcome (or its panic).
    Repro {
        /// The target.
        #[arg(long)]
        target: String,
        /// A `.case` file written by `run`.
        file: PathBuf,
    },
    /// Lists the targets.
    List,
}

fn say(line: &str) {
    let _ = writeln!(std::io::stdout(), "{line}");
}

fn run_all(
    names: &[String],
    opts: &Options,
    table: Option<&PathBuf>,
) -> robottt_fuzz::Result<bool> {
    let mut clean = true;
    for name in names {
        let mut t = targets::make(name)?;
        let r = engine::campaign(t.as_mut(), opts)?;
        say(&r.summary());
        if let Some(path) = table {
            let mut f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(|e| robottt_fuzz::Error::io("open", path, e))?;
            writeln!(f, "{}", r.table_row())
                .map_err(|e| robottt_fuzz::Error::io("write", path, e))?;
        }
        clean &= r.clean();
    }
    Ok(clean)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::List => {
            for n in targets::NAMES {
                say(n);
            }
            Ok(true)
        }
        Command::Run {
            targets: names,
            cases,
            seconds,
            seed,
            case_limit,
            alloc_mib,
            out,
            table,
        } => {
            let names: Vec<String> = if names.is_empty() {
                targets::NAMES.iter().map(|s| (*s).to_owned()).collect()
            } else {
                names
            };
            let mut opts = Options::new(seed, cases, Duration::from_secs_f64(seconds));
            opts.case_limit = Duration::from_secs_f64(case_limit);
            opts.bounds = robottt_fuzz::alloc::Bounds {
                single: alloc_mib << 20,
                live: 2 * (alloc_mib << 20),
            };
            opts.out_dir = out;
            run_all(&names, &opts, table.as_ref())
        }
        Command::Repro { target, file } => (|| {
            let mut t = targets::make(&target)?;
            let input = engine::load_case(&file)?;
            match engine::replay(t.as_mut(), &input) {
                Ok(o) => {
                    say(&format!("{o:?}"));
                    Ok(o.violation.is_none())
                }
                Err(panic) => {
                    say(&format!("panic: {panic}"));
                    Ok(false)
                }
            }
        })(),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "robottt-fuzz: {e}");
            ExitCode::from(2)
        }
    }
}
