//! GFLOP/s of the step's matrix shapes: faer (sequential) against the engine's kernels
//! (`ttt_core::kernels`), best of many repetitions (robust to a loaded machine).
//!
//! `cargo run --release --example gemm_shapes`
#![allow(clippy::print_stdout)]

use std::hint::black_box;
use std::time::Instant;

use robottt::ttt_core::faer::{self, Accum, Par};
use robottt::ttt_core::{Matrix, kernels, tensor::gemm};

fn best_ns(reps: usize, mut f: impl FnMut()) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_nanos() as f64);
    }
    best
}

fn main() {
    println!("kernel ISA: {:?}", kernels::isa());
    println!(
        "{:>16} {:>12} {:>12} {:>12} {:>12}",
        "m x k x n", "faer GF/s", "rows GF/s", "packed GF/s", "faer panels"
    );
    for &(m, k, n) in &[
        (21, 64, 256),
        (21, 256, 64),
        (21, 256, 256),
        (21, 256, 768),
        (21, 256, 1024),
        (21, 1024, 256),
        // The head's products over 8 episodes at once (`Policy::step_batch`, B = 8).
        (168, 256, 768),
        (168, 256, 1024),
        (168, 1024, 256),
        (240, 256, 768),
        (240, 256, 1024),
        (240, 1024, 256),
        (512, 512, 512),
    ] {
        let a = Matrix::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.01);
        let b = Matrix::<f32>::from_fn(k, n, |i, j| ((i * 5 + j) % 11) as f32 * 0.01);
        let mut c = Matrix::<f32>::zeros(m, n);
        let reps = (2e9 / (2.0 * (m * k * n) as f64)).clamp(20.0, 2000.0) as usize;
        let t_faer = best_ns(reps, || {
            faer::linalg::matmul::matmul(
                c.as_mut(),
                Accum::Replace,
                a.as_ref(),
                b.as_ref(),
                1.0,
                Par::Seq,
            );
            black_box(&c);
        });
        let t_eng = best_ns(reps, || {
            gemm(c.as_mut(), Accum::Replace, a.as_ref(), b.as_ref(), 1.0);
            black_box(&c);
        });
        let packed = kernels::PackedMatrix::pack(k, n, b.data());
        let t_packed = best_ns(reps, || {
            packed.matmul_kernel_into(c.as_mut(), a.as_ref(), 1.0, false);
            black_box(&c);
        });
        let t_panels = best_ns(reps, || {
            packed.matmul_faer_into(c.as_mut(), a.as_ref(), 1.0, false);
            black_box(&c);
        });
        let fl = 2.0 * (m * k * n) as f64;
        println!(
            "{:>16} {:>12.1} {:>12.1} {:>12.1} {:>12.1}",
            format!("{m}x{k}x{n}"),
            fl / t_faer,
            fl / t_eng,
            fl / t_packed,
            fl / t_panels
        );
    }
}
