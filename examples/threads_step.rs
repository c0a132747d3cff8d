//! One thread against two for a full `small` step after a long context: the policy runs
//! to each context length (context-only steps), keeps a snapshot there, then records
//! rounds in which every (context, thread count) pair restores its snapshot and times one
//! full step, so that the machine's drift hits every pair alike (docs/benchmarks.md,
//! "Two threads").
//!
//! `cargo run --release --example threads_step -- [--preset small] [--mixer ttt_mlp]
//! [--contexts 1024,8192] [--rounds 40] [--threads 1,2] [--prefetch on[,off]]`
//!
//! `--prefetch on,off` adds the kernel without its prefetching to every round
//! (`kernels::use_prefetch`), for the before/after of docs/benchmarks.md "Prefetching the
//! weights".
#![allow(clippy::print_stdout)]

use std::time::Instant;

use robottt::checkpoint::random_policy;
use robottt::ttt_core::kernels;
use robottt::{Frame, MixerKind, Observation, PolicyConfig, TensorRef};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// A comma-separated list of positive integers, or an error naming the flag and the item.
fn list(v: &str, what: &str) -> Result<Vec<usize>, String> {
    v.split(',')
        .map(|s| match s.trim().parse::<usize>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(format!("{what}: expected positive integers, got {s:?}")),
        })
        .collect()
}

fn pct(xs: &[f64], q: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// A comma-separated list of `on` / `off`, or an error naming `--prefetch` and the item.
fn switches(v: &str) -> Result<Vec<bool>, String> {
    v.split(',')
        .map(|v| match v.trim() {
            "on" => Ok(true),
            "off" => Ok(false),
            other => Err(format!("--prefetch: expected on or off, got {other:?}")),
        })
        .collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let mixer: MixerKind = arg(&args, "--mixer").unwrap_or("ttt_mlp".into()).parse()?;
    let contexts = list(
        &arg(&args, "--contexts").unwrap_or("1024,8192".into()),
        "--contexts",
    )?;
    let threads = list(
        &arg(&args, "--threads").unwrap_or("1,2".into()),
        "--threads",
    )?;
    let prefetch = switches(&arg(&args, "--prefetch").unwrap_or("on".into()))?;
    // Every (threads, prefetch) pair is one column of the interleaved rounds.
    let variants: Vec<(usize, bool)> = threads
        .iter()
        .flat_map(|&n| prefetch.iter().map(move |&f| (n, f)))
        .collect();
    let rounds: usize = arg(&args, "--rounds").map_or(Ok(40), |v| v.parse())?;
    if rounds == 0 {
        return Err("--rounds must be at least 1".into());
    }
    let preset = arg(&args, "--preset").unwrap_or("small".into());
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
    p.set_threads(*threads.iter().max().unwrap_or(&1))?;

    let t0 = Instant::now();
    let mut snapshots = Vec::new();
    let mut t = 0usize;
    for &ctx in &contexts {
        while (p.context_len() as usize) < ctx {
            let f = Frame {
                images: TensorRef::new(&frames[t % frames.len()], &shape),
                instruction,
                is_first: t == 0,
            };
            p.observe_context(&f)?;
            t += 1;
        }
        println!(
            "context {ctx} reached at {:.0} s",
            t0.elapsed().as_secs_f64()
        );
        snapshots.push(p.state());
    }
    let mut ms = vec![vec![Vec::with_capacity(rounds); variants.len()]; contexts.len()];
    for r in 0..rounds + 2 {
        for (ci, snap) in snapshots.iter().enumerate() {
            for (ti, &(n, f)) in variants.iter().enumerate() {
                p.restore(snap)?;
                p.set_threads(n)?;
                kernels::use_prefetch(f);
                let obs = Observation {
                    images: TensorRef::new(&frames[(r + ci) % frames.len()], &shape),
                    state: TensorRef::vector(&q),
                    instruction,
                    is_first: false,
                    noise: None,
                };
                let s = Instant::now();
                p.step_into(&obs, &mut out)?;
                if r >= 2 {
                    ms[ci][ti].push(s.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
    }
    println!(
        "{preset} {mixer}, {rounds} interleaved rounds (2 warm-up rounds dropped), ms per full \
         step; GFLOP/s at the p50 (PolicyConfig::step_flops)"
    );
    let gflop: Vec<f64> = contexts
        .iter()
        .map(|&c| cfg.step_flops(instruction.len(), c as u64).total() / 1e9)
        .collect();
    print_table(&contexts, &variants, &ms, &gflop);
    Ok(())
}

/// One row per (context, threads, prefetch): p50, p99, max, p50 against the context's first
/// variant, and GFLOP/s at the p50.
fn print_table(
    contexts: &[usize],
    variants: &[(usize, bool)],
    ms: &[Vec<Vec<f64>>],
    gflop: &[f64],
) {
    println!(
        "{:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>14} {:>10} {:>8}",
        "context", "threads", "prefetch", "p50", "p99", "max", "p50 / first", "GFLOP", "GFLOP/s"
    );
    for (ci, &ctx) in contexts.iter().enumerate() {
        let base = pct(&ms[ci][0], 0.5);
        for (ti, &(n, f)) in variants.iter().enumerate() {
            let v = &ms[ci][ti];
            let f = if f { "on" } else { "off" };
            println!(
                "{ctx:>8} {n:>8} {f:>8} {:>8.1} {:>8.1} {:>8.1} {:>14.2} {:>10.3} {:>8.1}",
                pct(v, 0.5),
                pct(v, 0.99),
                pct(v, 1.0),
                pct(v, 0.5) / base,
                gflop[ci],
                gflop[ci] / pct(v, 0.5) * 1e3
            );
        }
    }
}
