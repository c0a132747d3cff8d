//! Where a full step's time goes, on one thread and on two: the products that
//! `set_threads` splits, the products that stay on the calling thread, and the rest (the
//! elementwise passes, norms, softmax, copies and the flow-matching loop's bookkeeping),
//! counted by `ttt_core::ledger`. Interleaved rounds from one snapshot after a long
//! context, as `threads_step`, each thread count also timed with the counting off (its
//! overhead), and the GEMM peak of the same run. From these it prints the two bounds of
//! docs/benchmarks.md "What stays on one thread": the 2-thread ratio with the rest left as
//! it is, and the step's share of the peak if every product ran at the peak.
//!
//! `cargo run --release --example step_breakdown -- [--preset small] [--mixer ttt_mlp]
//! [--context 1024] [--rounds 60] [--threads 1,2]`
#![allow(clippy::print_stdout)]

use std::time::Instant;

use robottt::checkpoint::random_policy;
use robottt::ttt_core::ledger::{self, Ledger};
use robottt::{Frame, MixerKind, Observation, PolicyConfig, TensorRef};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[(v.len() - 1) / 2]
}

fn p99(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * 0.99).round() as usize]
}

/// One (threads, counting) column of the rounds: each round's step, and when counting,
/// its products.
struct Column {
    threads: usize,
    counted: bool,
    step_ms: Vec<f64>,
    ledgers: Vec<Ledger>,
}

impl Column {
    /// Per-round medians, ms: split products, products on one thread, the rest.
    fn parts(&self) -> (f64, f64, f64) {
        let split: Vec<f64> = self.ledgers.iter().map(|l| l.split.ms()).collect();
        let single: Vec<f64> = self.ledgers.iter().map(|l| l.single.ms()).collect();
        let rest: Vec<f64> = self
            .ledgers
            .iter()
            .zip(&self.step_ms)
            .map(|(l, s)| s - l.split.ms() - l.single.ms())
            .collect();
        (median(&split), median(&single), median(&rest))
    }

    /// GFLOP/s over all rounds: split products, products on one thread.
    fn rates(&self) -> (f64, f64) {
        let sum = |f: &dyn Fn(&Ledger) -> ledger::Products| {
            self.ledgers
                .iter()
                .map(f)
                .fold(ledger::Products::default(), |a, b| ledger::Products {
                    calls: a.calls + b.calls,
                    nanos: a.nanos + b.nanos,
                    macs: a.macs + b.macs,
                })
        };
        (sum(&|l| l.split).gflops(), sum(&|l| l.single).gflops())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let mixer: MixerKind = arg(&args, "--mixer").unwrap_or("ttt_mlp".into()).parse()?;
    let preset = arg(&args, "--preset").unwrap_or("small".into());
    let context: usize = arg(&args, "--context").map_or(Ok(1024), |v| v.parse())?;
    let rounds: usize = arg(&args, "--rounds").map_or(Ok(60), |v| v.parse())?;
    if rounds == 0 {
        return Err("--rounds must be at least 1".into());
    }
    let threads: Vec<usize> = arg(&args, "--threads")
        .unwrap_or("1,2".into())
        .split(',')
        .map(|s| match s.trim().parse::<usize>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(format!("--threads: expected positive integers, got {s:?}")),
        })
        .collect::<Result<_, _>>()?;
    let cfg = PolicyConfig::preset(&preset, mixer)
        .ok_or_else(|| format!("--preset: no preset {preset:?} (tiny, small, base)"))?;
    let mut p = random_policy(&cfg, 7)?;
    let shape = [cfg.n_cams, cfg.image_size, cfg.image_size, 3];
    let frames: Vec<Vec<u8>> = (0..16)
        .map(|f| {
            (0..cfg.frame_len())
                .map(|i| ((i * 7 + f * 31) % 251) as u8)
                .collect()
        })
        .collect();
    let q: Vec<f32> = (0..cfg.state_dim).map(|i| i as f32 * 0.05).collect();
    let mut out = vec![0.0f32; cfg.horizon * cfg.action_dim];
    let instruction = "put the red part in the left socket";
    p.set_threads(threads.iter().copied().max().unwrap_or(1))?;
    for t in 0..context {
        let f = Frame {
            images: TensorRef::new(&frames[t % frames.len()], &shape),
            instruction,
            is_first: t == 0,
        };
        p.observe_context(&f)?;
    }
    let snapshot = p.state();
    let (faer_peak, kernel_peak) = ledger::gemm_peak();
    let peak = faer_peak.max(kernel_peak);

    let mut columns: Vec<Column> = threads
        .iter()
        .flat_map(|&n| {
            [false, true].map(|counted| Column {
                threads: n,
                counted,
                step_ms: Vec::with_capacity(rounds),
                ledgers: Vec::with_capacity(rounds),
            })
        })
        .collect();
    for r in 0..rounds + 2 {
        for col in &mut columns {
            p.restore(&snapshot)?;
            p.set_threads(col.threads)?;
            let obs = Observation {
                images: TensorRef::new(&frames[r % frames.len()], &shape),
                state: TensorRef::vector(&q),
                instruction,
                is_first: false,
                noise: None,
            };
            ledger::take();
            ledger::count(col.counted);
            let s = Instant::now();
            p.step_into(&obs, &mut out)?;
            let ms = s.elapsed().as_secs_f64() * 1e3;
            ledger::count(false);
            let l = ledger::take();
            if r >= 2 {
                col.step_ms.push(ms);
                if col.counted {
                    col.ledgers.push(l);
                }
            }
        }
    }
    let gflop = cfg.step_flops(instruction.len(), context as u64).total() / 1e9;
    report(&preset, mixer, context, rounds, &columns, gflop, peak);
    Ok(())
}

/// The table, then the two bounds read from the first and last thread counts.
fn report(
    preset: &str,
    mixer: MixerKind,
    context: usize,
    rounds: usize,
    columns: &[Column],
    gflop: f64,
    peak: f64,
) {
    println!(
        "{preset} {mixer} at context {context}, {rounds} interleaved rounds (2 warm-up dropped); \
         GEMM peak of this run (512³, 1 thread) {peak:.1} GFLOP/s; the step {gflop:.3} GFLOP \
         (PolicyConfig::step_flops)"
    );
    println!(
        "{:>7} {:>8} {:>8} {:>8} {:>9} {:>9} {:>9} {:>10} {:>10} {:>9}",
        "threads",
        "counted",
        "p50 ms",
        "p99 ms",
        "split ms",
        "single ms",
        "rest ms",
        "split GF/s",
        "single GF/s",
        "% peak"
    );
    for c in columns {
        let (p50, tail) = (median(&c.step_ms), p99(&c.step_ms));
        let pct = 100.0 * gflop / (p50 * 1e-3) / peak;
        if c.counted {
            let (split, single, rest) = c.parts();
            let (gs, g1) = c.rates();
            println!(
                "{:>7} {:>8} {p50:>8.2} {tail:>8.2} {split:>9.2} {single:>9.2} {rest:>9.2} \
                 {gs:>10.1} {g1:>10.1} {pct:>9.1}",
                c.threads, "yes"
            );
        } else {
            println!(
                "{:>7} {:>8} {p50:>8.2} {tail:>8.2} {:>9} {:>9} {:>9} {:>10} {:>10} {pct:>9.1}",
                c.threads, "no", "", "", "", "", ""
            );
        }
    }
    let counted: Vec<&Column> = columns.iter().filter(|c| c.counted).collect();
    let (Some(one), Some(many)) = (counted.first(), counted.last()) else {
        return;
    };
    let (s1, q1, r1) = one.parts();
    let t1 = s1 + q1 + r1;
    let macs: u64 = one
        .ledgers
        .iter()
        .map(|l| l.split.macs + l.single.macs)
        .sum();
    let product_gflop = 2.0 * macs as f64 / one.ledgers.len() as f64 / 1e9;
    println!(
        "\n{} thread(s): split products {:.0}% of the step, products on one thread {:.0}%, \
         the rest {:.0}%; the products do {product_gflop:.3} GFLOP of the step's {gflop:.3}",
        one.threads,
        100.0 * s1 / t1,
        100.0 * q1 / t1,
        100.0 * r1 / t1
    );
    let at_peak = product_gflop / peak * 1e3 + r1;
    println!(
        "every product at the peak, the rest as it is: {at_peak:.2} ms, {:.0}% of the peak",
        100.0 * gflop / (at_peak * 1e-3) / peak
    );
    if many.threads > one.threads {
        let (s2, q2, r2) = many.parts();
        println!(
            "{} threads: split products {s1:.2} → {s2:.2} ms ({:.2}×), products on one \
             thread {q1:.2} → {q2:.2}, the rest {r1:.2} → {r2:.2}; counted ratio {:.2}",
            many.threads,
            s1 / s2,
            (s2 + q2 + r2) / t1
        );
        println!(
            "with the split products' time at zero the ratio would be {:.2}; for 0.6 they \
             would need {}",
            (q1 + r1) / t1,
            if 0.6 * t1 > q1 + r1 {
                format!("a {:.2}× speedup", s1 / (0.6 * t1 - q1 - r1))
            } else {
                "more than all of their time".into()
            }
        );
    }
}
