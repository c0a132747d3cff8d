//! Step latency against context length (issue #8): for each temporal mixer and each
//! context length, the `small` policy's full step (VL encoder, cross-attention keys and
//! values, K = 4 evaluations of 4 DiT blocks, commit) after really running that many
//! steps from `is_first`. Every earlier step runs through the engine on its own frame and
//! advances the state; nothing is faked or skipped. By default those earlier steps are
//! context-only steps (`Policy::observe_context`: the VL encoder and one evaluation, as
//! for a frame of an in-context video), which keeps 4 × 8K steps within the budget;
//! `ROBOTTT_BENCH_WARMUP=step` makes them full action steps (about 2.5× longer).
//!
//! ```text
//! cargo bench --bench latency_vs_context             # 1K, 2K, 4K, 8K (kv_attention to 2K)
//! cargo bench --bench latency_vs_context -- --quick  # 32 .. 256: a smoke run (~1 min)
//! ```
//! Environment: `ROBOTTT_BENCH_QUICK=1` (same as `--quick`), `ROBOTTT_BENCH_KV_MAX=8192`
//! (kv_attention's longest context: its step cost grows linearly, so reaching 8K means
//! running about 8K × 0.4 s), `ROBOTTT_BENCH_MIXERS=ttt_mlp,gdn` (a subset).
//!
//! Criterion's results land at `target/criterion/latency_vs_context/<mixer>/<context>/`.
//! The recorded steps of a fixed-size state are then timed in interleaved rounds from
//! snapshots of each context (see `main`: the machine's speed drifts more than the effect
//! measured). Every recorded step's own latency, the state's memory and the step's FLOPs go to
//! `target/latency_vs_context/<mixer>_<context>.json`, and this machine's f32 GEMM peak
//! (measured in the same run) to `target/latency_vs_context/machine.json`, for
//! `python benches/report.py` (docs/benchmarks.md).
#![allow(clippy::print_stderr, missing_docs)]

use std::cell::RefCell;
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, SamplingMode};
use robottt::checkpoint::random_policy;
use robottt::ttt_core::{kernels, ledger};
use robottt::{Frame, MixerKind, Observation, Policy, PolicyConfig, TensorRef};
use serde_json::json;

const INSTRUCTION: &str = "put the red part in the left socket";
const MIXERS: [MixerKind; 5] = [
    MixerKind::TttMlp,
    MixerKind::TttLinear,
    MixerKind::Gdn,
    MixerKind::KvAttention,
    MixerKind::None,
];

fn policy(mixer: MixerKind) -> Policy {
    let cfg = PolicyConfig::preset("small", mixer).expect("small preset");
    random_policy(&cfg, 7).expect("policy builds")
}

/// A stream of distinct observations (8 frames and proprioceptions, cycled).
struct Feed {
    frames: Vec<Vec<u8>>,
    states: Vec<Vec<f32>>,
    shape: [usize; 4],
    out: Vec<f32>,
    t: usize,
}

impl Feed {
    fn new(cfg: &PolicyConfig) -> Self {
        let frames = (0..8)
            .map(|f| {
                (0..cfg.frame_len())
                    .map(|i| ((i * 31 + f * 977) % 251) as u8)
                    .collect()
            })
            .collect();
        let states = (0..8)
            .map(|f| {
                (0..cfg.state_dim)
                    .map(|i| ((i + f) as f32 * 0.37).sin())
                    .collect()
            })
            .collect();
        Self {
            frames,
            states,
            shape: [cfg.n_cams, cfg.image_size, cfg.image_size, 3],
            out: vec![0.0; cfg.horizon * cfg.action_dim],
            t: 0,
        }
    }

    /// One context-only step (`is_first` on the very first).
    fn context_step(&mut self, p: &mut Policy) {
        let i = self.t % self.frames.len();
        let f = Frame {
            images: TensorRef::new(&self.frames[i], &self.shape),
            instruction: INSTRUCTION,
            is_first: self.t == 0,
        };
        p.observe_context(black_box(&f)).expect("context step");
        self.t += 1;
    }

    /// One full step; `is_first` only on the very first.
    fn step(&mut self, p: &mut Policy) {
        let i = self.t % self.frames.len();
        let obs = Observation {
            images: TensorRef::new(&self.frames[i], &self.shape),
            state: TensorRef::vector(&self.states[i]),
            instruction: INSTRUCTION,
            is_first: self.t == 0,
            noise: None,
        };
        p.step_into(black_box(&obs), &mut self.out).expect("step");
        black_box(&self.out);
        self.t += 1;
    }
}

/// One measured context length of one mixer.
struct Point {
    ctx: u64,
    start: u64,
    end: u64,
    snapshot: Vec<u8>,
    sequential: Vec<u64>,
    interleaved: Vec<u64>,
    bytes: robottt::StateBytes,
    flops: f64,
}

fn out_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target"));
    target.join("latency_vs_context")
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

// One scenario read top to bottom (tests and benches are exempt from the length bound).
#[allow(clippy::too_many_lines)]
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick")
        || std::env::var("ROBOTTT_BENCH_QUICK").is_ok_and(|v| v == "1");
    let contexts: &[u64] = if quick {
        &[32, 64, 128, 256]
    } else {
        &[1024, 2048, 4096, 8192]
    };
    let kv_max: u64 = std::env::var("ROBOTTT_BENCH_KV_MAX")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if quick { 256 } else { 2048 });
    let only: Option<Vec<MixerKind>> = std::env::var("ROBOTTT_BENCH_MIXERS").ok().map(|v| {
        v.split(',')
            .map(|m| m.trim().parse().expect("ROBOTTT_BENCH_MIXERS: mixer names"))
            .collect()
    });
    let full_warmup = std::env::var("ROBOTTT_BENCH_WARMUP").is_ok_and(|v| v == "step");
    let dir = out_dir();
    std::fs::create_dir_all(&dir).expect("create the results directory");

    let (faer_gf, engine_gf) = ledger::gemm_peak();
    let machine = json!({
        "gemm_peak_gflops": faer_gf.max(engine_gf),
        "gemm_faer_gflops": faer_gf,
        "gemm_engine_gflops": engine_gf,
        "gemm": "512x512x512 f32, 1 thread, best of 40 (faer and the engine's packed kernel)",
        "cpu": cpu_name(),
        "isa": format!("{:?}", kernels::isa()),
        "threads": 1,
    });
    std::fs::write(dir.join("machine.json"), machine.to_string()).expect("write machine.json");
    eprintln!(
        "GEMM peak (512³, 1 thread): faer {faer_gf:.1} GFLOP/s, engine {engine_gf:.1} GFLOP/s"
    );

    // `--quick` and `--bench` belong to us and cargo; criterion gets the rest (filters etc.).
    let mut c = Criterion::default()
        .warm_up_time(Duration::from_millis(1))
        .measurement_time(Duration::from_millis(if quick { 400 } else { 2500 }))
        .sample_size(10)
        .configure_from_args();
    let mut group = c.benchmark_group("latency_vs_context");
    group.sampling_mode(SamplingMode::Flat);
    for mixer in MIXERS {
        if only.as_ref().is_some_and(|o| !o.contains(&mixer)) {
            continue;
        }
        let mut p = policy(mixer);
        let cfg = p.config().clone();
        let feed = RefCell::new(Feed::new(&cfg));
        let mut points: Vec<Point> = Vec::new();
        for &ctx in contexts {
            if mixer == MixerKind::KvAttention && ctx > kv_max {
                eprintln!("kv_attention: context {ctx} skipped (ROBOTTT_BENCH_KV_MAX = {kv_max})");
                continue;
            }
            let t0 = Instant::now();
            let from = p.context_len();
            while p.context_len() < ctx {
                if full_warmup {
                    feed.borrow_mut().step(&mut p);
                } else {
                    feed.borrow_mut().context_step(&mut p);
                }
                let done = p.context_len();
                if done.is_multiple_of(512) {
                    eprintln!(
                        "  {mixer}: {done}/{ctx} steps of context ({:.0} s)",
                        t0.elapsed().as_secs_f64()
                    );
                }
            }
            eprintln!(
                "{mixer}: ran {} steps to context {ctx} in {:.1} s",
                ctx - from,
                t0.elapsed().as_secs_f64()
            );
            let start = p.context_len();
            // The state at exactly `ctx` steps, for the interleaved rounds below.
            let snapshot = p.state();
            let step_ns = RefCell::new(Vec::<u64>::new());
            group.bench_function(BenchmarkId::new(mixer.name(), ctx), |b| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        let t = Instant::now();
                        feed.borrow_mut().step(&mut p);
                        let dt = t.elapsed();
                        step_ns.borrow_mut().push(dt.as_nanos() as u64);
                        total += dt;
                    }
                    total
                })
            });
            let sequential = step_ns.into_inner();
            let bytes = p.state_bytes();
            let flops = cfg.step_flops(INSTRUCTION.len(), start).total();
            let end = p.context_len();
            points.push(Point {
                ctx,
                start,
                end,
                snapshot,
                sequential,
                interleaved: Vec::new(),
                bytes,
                flops,
            });
        }
        // The machine's speed drifts by ±10% over minutes here, more than the effect being
        // measured. So the recorded steps of a fixed-size state are taken in rounds: each
        // round restores the state of every context in turn (outside the timing) and times
        // one full step from it. Drift then hits every context alike. The KV cache is
        // restored too slowly for this (hundreds of MB); kv_attention keeps the steps
        // criterion ran in a row, topped up to the same count.
        let want = if quick { 30 } else { 100 };
        if mixer == MixerKind::KvAttention {
            for pt in &mut points {
                p.restore(&pt.snapshot).expect("restore");
                pt.interleaved = pt.sequential.clone();
                while pt.interleaved.len() < want {
                    let t = Instant::now();
                    feed.borrow_mut().step(&mut p);
                    pt.interleaved.push(t.elapsed().as_nanos() as u64);
                }
                pt.end = p.context_len();
            }
        } else {
            for _ in 0..want {
                for pt in &mut points {
                    p.restore(&pt.snapshot).expect("restore");
                    let t = Instant::now();
                    feed.borrow_mut().step(&mut p);
                    pt.interleaved.push(t.elapsed().as_nanos() as u64);
                }
            }
        }
        for pt in points {
            let (ctx, start, bytes, flops) = (pt.ctx, pt.start, pt.bytes, pt.flops);
            let point = json!({
                "mixer": mixer.name(),
                "preset": cfg.name,
                "context": ctx,
                "context_start": start,
                "context_end": pt.end,
                "method": if mixer == MixerKind::KvAttention { "sequential" } else { "interleaved" },
                "threads": 1,
                "quick": quick,
                "warmup": if full_warmup { "step" } else { "observe_context" },
                "step_ns": pt.interleaved,
                "step_ns_criterion": pt.sequential,
                "state_bytes": {
                    "fast_weights": bytes.fast_weights,
                    "kv_cache": bytes.kv_cache,
                    "total": bytes.total(),
                },
                "flops_per_step": flops,
            });
            let path = dir.join(format!("{}_{ctx}.json", mixer.name()));
            std::fs::write(&path, point.to_string()).expect("write the point's JSON");
        }
    }
    group.finish();
    c.final_summary();
}
