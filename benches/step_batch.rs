//! Throughput of `Policy::step_batch` against single steps, at the Rust level, with
//! distinct states and observations per episode (docs/benchmarks.md, "Batched episodes").
//!
//! For each size and mixer: B episodes, each first advanced through its own 8 steps; then
//! rounds that time, interleaved, (a) B single steps, one per episode (`step_batch` of one
//! episode, the same weights and episodes), (b) the policy's own `step_into` B times, and
//! (c) one `step_batch` of all B. Reports the p50 / p99 per round and the throughput ratio
//! (a) / (c). `cargo bench --bench step_batch -- [--batch B] [--rounds N] [--sizes tiny,small]`.
#![allow(clippy::print_stdout)]

use std::hint::black_box;
use std::time::Instant;

use robottt::checkpoint::random_policy;
use robottt::{MixerKind, Observation, Policy, PolicyConfig, TensorRef};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

struct Inputs {
    images: Vec<Vec<u8>>,
    states: Vec<Vec<f32>>,
    shape: [usize; 4],
}

impl Inputs {
    fn new(cfg: &PolicyConfig, b: usize, t: usize) -> Self {
        Self {
            images: (0..b)
                .map(|e| {
                    (0..cfg.frame_len())
                        .map(|i| ((i * 31 + e * 97 + t * 13) % 251) as u8)
                        .collect()
                })
                .collect(),
            states: (0..b)
                .map(|e| {
                    (0..cfg.state_dim)
                        .map(|i| ((i + 3 * e + t) as f32 * 0.37).sin())
                        .collect()
                })
                .collect(),
            shape: [cfg.n_cams, cfg.image_size, cfg.image_size, 3],
        }
    }

    fn obs(&self, e: usize, first: bool) -> Observation<'_> {
        Observation {
            images: TensorRef::new(&self.images[e], &self.shape),
            state: TensorRef::vector(&self.states[e]),
            instruction: "put the red part in the left socket",
            is_first: first,
            noise: None,
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let b: usize = arg(&args, "--batch").map_or(8, |v| v.parse().expect("--batch"));
    let rounds: usize = arg(&args, "--rounds").map_or(30, |v| v.parse().expect("--rounds"));
    let sizes = arg(&args, "--sizes").unwrap_or_else(|| "tiny,small".into());
    let threads: usize = arg(&args, "--threads").map_or(1, |v| v.parse().expect("--threads"));
    robottt::ttt_core::kernels::set_threads(threads);
    println!(
        "B = {b}, {rounds} interleaved rounds, {threads} thread(s); times per round of B episode-steps"
    );
    println!(
        "{:>6} {:>12} {:>22} {:>22} {:>22} {:>10}",
        "size",
        "mixer",
        "B single p50/p99 ms",
        "B step_into p50/p99",
        "step_batch p50/p99",
        "speed-up"
    );
    for size in sizes.split(',') {
        for mixer in [MixerKind::TttMlp, MixerKind::Gdn, MixerKind::None] {
            let cfg = PolicyConfig::preset(size, mixer).expect("preset");
            let mut p: Policy = random_policy(&cfg, 7).expect("policy");
            let ha = cfg.horizon * cfg.action_dim;
            let mut eps: Vec<_> = (0..b).map(|e| p.new_episode(e as u64)).collect();
            let mut out = vec![0.0f32; b * ha];
            // Distinct states: each episode advanced through its own 8 steps.
            for t in 0..8 {
                let inp = Inputs::new(&cfg, b, t);
                let obs: Vec<_> = (0..b).map(|e| inp.obs(e, t == 0)).collect();
                p.step_batch(&mut eps, &obs, &mut out).expect("warm-up");
            }
            let inp = Inputs::new(&cfg, b, 99);
            let obs: Vec<_> = (0..b).map(|e| inp.obs(e, false)).collect();
            let (mut single, mut own, mut batch) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..rounds {
                let t = Instant::now();
                for e in 0..b {
                    p.step_batch(&mut eps[e..=e], &obs[e..=e], &mut out[..ha])
                        .expect("step");
                }
                black_box(&out);
                single.push(t.elapsed().as_secs_f64() * 1e3);
                let t = Instant::now();
                for o in &obs {
                    p.step_into(o, &mut out[..ha]).expect("step");
                }
                black_box(&out);
                own.push(t.elapsed().as_secs_f64() * 1e3);
                let t = Instant::now();
                p.step_batch(&mut eps, &obs, &mut out).expect("batch");
                black_box(&out);
                batch.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let (s50, s99) = (pct(&mut single, 0.5), pct(&mut single, 0.99));
            let (o50, o99) = (pct(&mut own, 0.5), pct(&mut own, 0.99));
            let (b50, b99) = (pct(&mut batch, 0.5), pct(&mut batch, 0.99));
            println!(
                "{:>6} {:>12} {:>22} {:>22} {:>22} {:>9.2}x",
                size,
                mixer.name(),
                format!("{s50:.2} / {s99:.2}"),
                format!("{o50:.2} / {o99:.2}"),
                format!("{b50:.2} / {b99:.2}"),
                s50 / b50
            );
        }
    }
}
