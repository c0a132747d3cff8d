//! `robottt-log`: inspect and repair RoboTTT episode logs (MCAP).
//!
//! ```text
//! robottt-log info FILE...      metadata, channels, steps, duration, outcome, truncation
//! robottt-log recover IN OUT    rewrite a cut-off log whole
//! robottt-log synth OUT         write a synthetic episode (for trying readers and viewers)
//! ```
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use robot_io::log::{
    EpisodeMeta, EpisodeReader, EpisodeWriter, ImageRef, Outcome, Source, StepFlags, StepRecord,
    recover,
};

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
    /// Write a synthetic episode: 3 cameras of 64x64, 14-D state and action, chunks of 16.
    Synth {
        /// Where to write it.
        output: PathBuf,
        /// Number of steps.
        #[arg(long, default_value_t = 90)]
        steps: u64,
        /// Sleep between steps, ms (to watch a live file, or to kill the writer mid-way).
        #[arg(long, default_value_t = 0)]
        delay_ms: u64,
    },
}

fn synth(path: &PathBuf, steps: u64, delay_ms: u64) -> robot_io::Result<u64> {
    let meta = EpisodeMeta {
        robot: "yam-bimanual".into(),
        task: "reach-cued".into(),
        instruction: "touch the cued block".into(),
        seed: 1,
        fps: 30.0,
        camera_names: vec!["top".into(), "left_wrist".into(), "right_wrist".into()],
        image_height: 64,
        image_width: 64,
        state_dim: 14,
        action_dim: 14,
        action_horizon: 16,
        continues: None,
    };
    let mut w = EpisodeWriter::create(path, &meta)?;
    for t in 0..steps {
        let phase = t as f32 / 30.0;
        let state: Vec<f32> = (0..14)
            .map(|j| (phase + j as f32 * 0.3).sin() * 0.5)
            .collect();
        let chunk: Vec<f32> = (0..16 * 14)
            .map(|k| (phase + (k / 14) as f32 / 30.0 + (k % 14) as f32 * 0.3).sin() * 0.5)
            .collect();
        // A gradient per camera whose blue channel moves with t.
        let frames: Vec<Vec<u8>> = (0..3u64)
            .map(|c| {
                (0..64u64 * 64)
                    .flat_map(|p| {
                        [
                            (p % 64 * 4) as u8,
                            (p / 64 * 4) as u8,
                            ((t * 8 + c * 80) % 256) as u8,
                        ]
                    })
                    .collect()
            })
            .collect();
        let images: Vec<ImageRef<'_>> = frames
            .iter()
            .map(|rgb| ImageRef {
                width: 64,
                height: 64,
                rgb,
            })
            .collect();
        w.write_step(&StepRecord {
            stamp_ns: t * 1_000_000_000 / 30,
            state: &state,
            images: &images,
            action_chunk: Some(&chunk),
            action_applied: Some(&chunk[..14]),
            flags: StepFlags {
                is_first: t == 0,
                context_only: false,
                supervise: true,
            },
            source: Source::Expert,
            stage: (t / 30) as i32,
            latency_ns: Some(5_000_000 + t),
        })?;
        if delay_ms > 0 {
            std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        }
    }
    w.finish(&Outcome {
        success: Some(true),
        stages_completed: 3,
    })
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
        Command::Synth {
            output,
            steps,
            delay_ms,
        } => match synth(&output, steps, delay_ms) {
            Ok(n) => {
                println!("wrote {n} steps to {}", output.display());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("robottt-log: {e}");
                ExitCode::FAILURE
            }
        },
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
