//! Writes a synthetic episode log (3 cameras, 14-D state and action, chunks of 16) to the
//! path given as the first argument, for trying readers and viewers on:
//! `cargo run -p robot-io --example synthetic_log -- /tmp/ep.mcap [steps]`.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use robot_io::log::{EpisodeMeta, EpisodeWriter, ImageRef, Outcome, Source, StepFlags, StepRecord};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or("usage: synthetic_log OUT.mcap [steps]")?;
    let steps: u64 = args.next().map_or(Ok(90), |s| s.parse())?;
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
    };
    let mut w = EpisodeWriter::create(&path, &meta)?;
    for t in 0..steps {
        let phase = t as f32 / 30.0;
        let state: Vec<f32> = (0..14)
            .map(|j| (phase + j as f32 * 0.3).sin() * 0.5)
            .collect();
        let chunk: Vec<f32> = (0..16 * 14)
            .map(|k| (phase + (k / 14) as f32 / 30.0 + (k % 14) as f32 * 0.3).sin() * 0.5)
            .collect();
        // A gradient that moves with t, different per camera.
        let frames: Vec<Vec<u8>> = (0..3u64)
            .map(|c| {
                (0..64 * 64)
                    .flat_map(|p| {
                        let (y, x) = (p / 64, p % 64);
                        [(x * 4) as u8, (y * 4) as u8, ((t * 8 + c * 80) % 256) as u8]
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
    }
    let n = w.finish(&Outcome {
        success: Some(true),
        stages_completed: 3,
    })?;
    println!("wrote {n} steps to {path}");
    Ok(())
}
