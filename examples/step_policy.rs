//! Load a checkpoint, run 100 control steps, print the step latency p50/p99.
//!
//! `cargo run --release --example step_policy -- [model.safetensors | MIXER]` (given a
//! mixer name such as `gdn` instead of a path, or nothing, it writes a random `small`
//! checkpoint of that mixer, default `ttt_mlp`, to a temp file first).
#![allow(clippy::print_stdout)]

use std::time::Instant;

use robottt::{MixerKind, Observation, Policy, PolicyConfig, TensorRef};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = std::env::args().nth(1);
    let mixer = match &arg {
        None => Some(MixerKind::TttMlp),
        Some(a) => a.parse::<MixerKind>().ok(),
    };
    let path = match (mixer, arg) {
        (None, Some(p)) => std::path::PathBuf::from(p),
        (Some(m), _) => {
            let p = std::env::temp_dir().join(format!("robottt-step-policy-small-{m}.safetensors"));
            let cfg = PolicyConfig::preset("small", m).ok_or("no preset")?;
            robottt::checkpoint::random_checkpoint(&p, &cfg, 1)?;
            println!("wrote a random small {m} checkpoint to {}", p.display());
            p
        }
        (None, None) => return Err("unreachable: no argument means ttt_mlp".into()),
    };
    let t0 = Instant::now();
    let mut policy = Policy::load(&path)?;
    let cfg = policy.config().clone();
    println!(
        "loaded {} ({} {}, d_model {}, {} DiT blocks, K = {}) in {:.1} ms",
        path.display(),
        cfg.name,
        cfg.mixer,
        cfg.d_model,
        cfg.dit_blocks,
        cfg.num_inference_steps,
        t0.elapsed().as_secs_f64() * 1e3
    );
    let shape = [cfg.n_cams, cfg.image_size, cfg.image_size, 3];
    let state = vec![0.1f32; cfg.state_dim];
    let mut lat = Vec::with_capacity(100);
    let mut last = None;
    for t in 0..100usize {
        let images: Vec<u8> = (0..cfg.frame_len())
            .map(|i| ((i + 3 * t) % 256) as u8)
            .collect();
        let obs = Observation {
            images: TensorRef::new(&images, &shape),
            state: TensorRef::vector(&state),
            instruction: "put the red part in the left socket",
            is_first: t == 0,
            noise: None,
        };
        let s = Instant::now();
        last = Some(policy.step(&obs)?);
        lat.push(s.elapsed().as_secs_f64() * 1e6);
    }
    lat.sort_by(|a, b| a.total_cmp(b));
    let pct = |q: f64| lat[((lat.len() - 1) as f64 * q).round() as usize];
    println!(
        "100 steps, context {}: p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs",
        policy.context_len(),
        pct(0.5),
        pct(0.99),
        pct(1.0)
    );
    if let Some(a) = last {
        println!("last chunk, step 0: {:?}", a.row(0));
    }
    Ok(())
}
