//! The episode writer's resident memory over a long episode, in parts or one file
//! (docs/reliability.md, "Soak"): `cargo run --release -p robot-io --example log_memory --
//! DIR STEPS PART_STEPS` (PART_STEPS 0: one file). Prints the RSS every 5,000 steps.
#![allow(clippy::print_stdout)]

use robot_io::log::{EpisodeMeta, EpisodeWriter, ImageRef, Outcome, Source, StepFlags, StepRecord};

fn rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/statm").unwrap_or_default();
    let pages: u64 = s
        .split_whitespace()
        .nth(1)
        .and_then(|p| p.parse().ok())
        .unwrap_or(0);
    pages * 4
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().ok_or("DIR STEPS PART_STEPS")?);
    let steps: u64 = args.next().ok_or("STEPS")?.parse()?;
    let part: u64 = args.next().ok_or("PART_STEPS")?.parse()?;
    let meta = EpisodeMeta {
        robot: "yam-bimanual".into(),
        task: "reach-cued".into(),
        instruction: "touch the cue".into(),
        seed: 7,
        fps: 30.0,
        camera_names: vec!["top".into()],
        image_height: 32,
        image_width: 32,
        state_dim: 14,
        action_dim: 14,
        action_horizon: 16,
        continues: None,
    };
    let rgb: Vec<u8> = (0..32 * 32 * 3).map(|i| (i * 7 % 251) as u8).collect();
    let state = [0.1f32; 14];
    let chunk = [0.2f32; 16 * 14];
    let mut file = 0;
    let mut w = EpisodeWriter::create(dir.join("p0.mcap"), &meta)?;
    for t in 0..steps {
        if part > 0 && t > 0 && t % part == 0 {
            w.finish(&Outcome {
                success: None,
                stages_completed: 0,
            })?;
            std::fs::remove_file(dir.join(format!("p{file}.mcap")))?;
            file += 1;
            w = EpisodeWriter::create(dir.join(format!("p{file}.mcap")), &meta)?;
        }
        let img = [ImageRef {
            width: 32,
            height: 32,
            rgb: &rgb,
        }];
        w.write_step(&StepRecord {
            stamp_ns: t * 33_333_333,
            state: &state,
            images: &img,
            action_chunk: Some(&chunk),
            action_applied: Some(&state),
            flags: StepFlags::default(),
            source: Source::Policy,
            stage: 0,
            latency_ns: Some(3_000_000),
        })?;
        if (t + 1) % 5000 == 0 {
            println!("{} {}", t + 1, rss_kib());
        }
    }
    w.finish(&Outcome {
        success: None,
        stages_completed: 0,
    })?;
    Ok(())
}
