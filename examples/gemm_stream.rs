//! GFLOP/s of the head's 21-row products when the weights are not in cache: many
//! distinct packed matrices, each multiplied once per pass (as the K evaluations of a
//! step read the head's ~23 MB), against the same product repeated in cache.
//!
//! `cargo run --release --example gemm_stream -- [--mib 64] [--passes 9]`
#![allow(clippy::print_stdout)]

use std::hint::black_box;
use std::time::Instant;

use robottt::ttt_core::{Matrix, kernels};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let mib: usize = arg(&args, "--mib").map_or(Ok(64), |v| v.parse())?;
    let passes: usize = arg(&args, "--passes").map_or(Ok(9), |v| v.parse())?;
    println!(
        "kernel ISA: {:?}; {mib} MiB of weights per shape, {passes} passes",
        kernels::isa()
    );
    println!(
        "{:>14} {:>14} {:>14} {:>14} {:>14}",
        "m x k x n", "kernel cached", "kernel stream", "faer cached", "faer stream"
    );
    for &(m, k, n) in &[
        (21, 256, 768),
        (21, 256, 1024),
        (21, 1024, 256),
        (240, 256, 768),
    ] {
        let count = (mib << 20) / (4 * k * n);
        let mats: Vec<_> = (0..count)
            .map(|s| {
                let b: Vec<f32> = (0..k * n)
                    .map(|i| ((i * 5 + s) % 11) as f32 * 0.01)
                    .collect();
                kernels::PackedMatrix::pack(k, n, &b)
            })
            .collect();
        let a = Matrix::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.01);
        let mut c = Matrix::<f32>::zeros(m, n);
        let fl = 2.0 * (m * k * n) as f64 * count as f64;
        let mut run = |faer: bool, stream: bool| {
            let t = Instant::now();
            for i in 0..count {
                let p = &mats[if stream { i } else { 0 }];
                if faer {
                    p.matmul_faer_into(c.as_mut(), a.as_ref(), 1.0, false);
                } else {
                    p.matmul_kernel_into(c.as_mut(), a.as_ref(), 1.0, false);
                }
                black_box(&c);
            }
            fl / t.elapsed().as_nanos() as f64
        };
        let mut r = [vec![], vec![], vec![], vec![]];
        for _ in 0..passes {
            r[0].push(run(false, false));
            r[1].push(run(false, true));
            r[2].push(run(true, false));
            r[3].push(run(true, true));
        }
        let [a0, a1, a2, a3] = r.map(median);
        println!(
            "{:>14} {a0:>14.1} {a1:>14.1} {a2:>14.1} {a3:>14.1}",
            format!("{m}x{k}x{n}")
        );
    }
    Ok(())
}
