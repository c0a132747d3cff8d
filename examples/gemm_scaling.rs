//! Do the two vCPUs add up? The aggregate GFLOP/s of the engine's packed kernel on the
//! step's shapes with one thread, and with two threads each running its own product at
//! once (no shared data, no synchronization inside a product): if the two vCPUs are one
//! physical core's hyperthreads, two threads give little more than one (docs/benchmarks.md,
//! "Two threads").
//!
//! `cargo run --release --example gemm_scaling`
#![allow(clippy::print_stdout)]

use std::hint::black_box;
use std::sync::Barrier;
use std::time::Instant;

use robottt::ttt_core::{Matrix, kernels};

/// Runs `reps` products of `[m, k] × [k, n]` on each of `threads` threads started together;
/// returns the aggregate GFLOP/s (all threads' work over the wall time of the slowest).
fn aggregate(m: usize, k: usize, n: usize, reps: usize, threads: usize) -> f64 {
    let barrier = Barrier::new(threads);
    let wall = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let barrier = &barrier;
                s.spawn(move || {
                    let a = Matrix::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3 + t) % 13) as f32);
                    let b = Matrix::<f32>::from_fn(k, n, |i, j| ((i * 5 + j + t) % 11) as f32);
                    let mut c = Matrix::<f32>::zeros(m, n);
                    let packed = kernels::PackedMatrix::pack(k, n, b.data());
                    for _ in 0..reps / 10 {
                        packed.matmul_into(c.as_mut(), a.as_ref(), 1.0, false);
                    }
                    barrier.wait();
                    let t0 = Instant::now();
                    for _ in 0..reps {
                        packed.matmul_into(c.as_mut(), a.as_ref(), 1.0, false);
                        black_box(&c);
                    }
                    t0.elapsed().as_secs_f64()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("worker"))
            .fold(0.0, f64::max)
    });
    (threads * reps) as f64 * 2.0 * (m * k * n) as f64 / wall / 1e9
}

fn main() {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("kernel ISA: {:?}; {cpus} CPUs available", kernels::isa());
    println!(
        "{:>16} {:>12} {:>12} {:>8}",
        "m x k x n", "1 thread", "2 threads", "ratio"
    );
    for &(m, k, n) in &[
        (21, 256, 768),
        (21, 1024, 256),
        (240, 256, 768),
        (240, 1024, 256),
        (512, 512, 512),
    ] {
        let reps = (4e9 / (2.0 * (m * k * n) as f64)).clamp(20.0, 4000.0) as usize;
        // Best of three of each, interleaved, so a drift of the machine hits both.
        let (mut one, mut two) = (0.0f64, 0.0f64);
        for _ in 0..3 {
            one = one.max(aggregate(m, k, n, reps, 1));
            two = two.max(aggregate(m, k, n, reps, 2));
        }
        println!(
            "{:>16} {:>12.1} {:>12.1} {:>8.2}",
            format!("{m}x{k}x{n}"),
            one,
            two,
            two / one
        );
    }
}
