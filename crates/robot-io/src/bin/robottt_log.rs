//! `robottt-log`: inspect and repair RoboTTT episode logs (MCAP).
//!
//! ```text
//! robottt-log info FILE...      metadata, channels, steps, duration, outcome, truncation
//! robottt-log recover IN OUT    rewrite a cut-off log whole
//! ```
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use robot_io::log::{EpisodeReader, recover};

#[derive(Parser)]
#[command(
    name = "robottt-log",
    about = "Inspect and repair RoboTTT episode logs (MCAP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print each file's metadata, channels, steps, duration, outcome and truncation.
    Info {
        /// Episode logs.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Rewrite a cut-off or damaged log as a whole file (every complete step kept).
    Recover {
        /// The damaged log.
        input: PathBuf,
        /// Where to write the repaired log (must not exist).
        output: PathBuf,
    },
}

fn info(path: &PathBuf) -> robot_io::Result<()> {
    let mut r = EpisodeReader::open(path)?;
    let m = r.meta().clone();
    println!("{}", path.display());
    println!(
        "  robot {:?}, task {:?}, seed {}, {} Hz",
        m.robot, m.task, m.seed, m.fps
    );
    println!("  instruction {:?}", m.instruction);
    println!(
        "  cameras {:?} at {}x{}, state_dim {}, action_dim {}, action_horizon {}",
        m.camera_names, m.image_width, m.image_height, m.state_dim, m.action_dim, m.action_horizon
    );
    let (mut first, mut last) = (None, 0u64);
    let mut result = Ok(());
    loop {
        match r.next_step() {
            Ok(Some(s)) => {
                first.get_or_insert(s.stamp_ns);
                last = s.stamp_ns;
            }
            Ok(None) => break,
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    let steps = r.steps_read();
    let duration = first.map_or(0.0, |f| (last - f) as f64 * 1e-9);
    println!("  steps {steps}, duration {duration:.3} s (first to last step)");
    println!("  channels:");
    for (topic, n) in r.channel_counts() {
        println!("    {topic:<24} {n} messages");
    }
    match r.outcome() {
        Some(o) => println!(
            "  outcome: success {}, stages completed {}",
            o.success.map_or("unknown".to_owned(), |s| s.to_string()),
            o.stages_completed
        ),
        None => println!("  outcome: not recorded (episode not finished)"),
    }
    if let Some(t) = r.truncation() {
        println!("  TRUNCATED: {t} (run `robottt-log recover`)");
    }
    result
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Info { files } => {
            let mut code = ExitCode::SUCCESS;
            for f in &files {
                if let Err(e) = info(f) {
                    eprintln!("robottt-log: {}: {e}", f.display());
                    code = ExitCode::FAILURE;
                }
            }
            code
        }
        Command::Recover { input, output } => {
            if output.exists() {
                eprintln!(
                    "robottt-log: {} exists; refusing to overwrite",
                    output.display()
                );
                return ExitCode::FAILURE;
            }
            match recover(&input, &output) {
                Ok(rep) => {
                    println!("recovered {} steps into {}", rep.steps, output.display());
                    if let Some(p) = rep.problem {
                        println!("input ended early: {p}");
                    }
                    if !rep.had_outcome {
                        println!("input had no outcome record: written as unknown");
                    }
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("robottt-log: {e}");
                    ExitCode::FAILURE
                }
            }
        }
    }
}
