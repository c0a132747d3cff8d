//! One temporal-layer step at the `small` size (d_model 256, 4 heads, 20 tokens a step):
//! update at W_t, read-out with W', commit. `cargo bench --bench ttt_step`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use robottt::ttt_core::init::{SplitMix64, random_mixer_weights};
use robottt::ttt_core::{
    Linear, Matrix, Mixer, MixerConfig, MixerKind, Pending, TemporalMixer, Weights,
};

const D_MODEL: usize = 256;
const HEADS: usize = 4;
const TOKENS: usize = 20;

fn layer(kind: MixerKind) -> Mixer {
    let cfg = MixerConfig::new(kind, D_MODEL, HEADS);
    let src = random_mixer_weights(&cfg, "t", 1).expect("random weights");
    Weights::new(src)
        .build(|w| Mixer::load(&cfg, &w.pp("t")))
        .expect("layer loads")
}

fn step_bench(c: &mut Criterion) {
    let mut rng = SplitMix64::new(3);
    let x = Matrix::from_fn(TOKENS, D_MODEL, |_, _| rng.uniform() as f32);
    for kind in [MixerKind::TttMlp, MixerKind::TttLinear, MixerKind::Gdn] {
        let m = layer(kind);
        let mut state = m.new_state();
        let mut pending = Pending::new();
        c.bench_function(&format!("{kind}_step_d256_h4_n20"), |b| {
            b.iter(|| {
                let out = m
                    .step(black_box(&x), &mut state, &mut pending)
                    .expect("step");
                black_box(out)
            })
        });
    }
    // The building block every projection uses.
    let w = Matrix::from_fn(D_MODEL, D_MODEL, |_, _| rng.uniform() as f32);
    let lin = Linear::new("bench", w, None).expect("linear");
    let mut out = Matrix::default();
    c.bench_function("linear_20x256x256", |b| {
        b.iter(|| lin.forward_into(black_box(&x), &mut out).expect("linear"))
    });
}

criterion_group!(benches, step_bench);
criterion_main!(benches);
