//! Full policy step latency (VL encoder, cross-attention keys/values, K = 4 Euler
//! evaluations of 4 DiT blocks, commit) at the `small` size (3 cameras 64×64, d_model 256)
//! for every temporal mixer, at context 0 (`is_first` on every step). The checkpoint is
//! random, built in memory: no Python needed. `cargo bench --bench policy_step`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use robottt::checkpoint::random_policy;
use robottt::{MixerKind, Observation, Policy, PolicyConfig, TensorRef};

fn policy(mixer: MixerKind) -> Policy {
    let cfg = PolicyConfig::preset("small", mixer).expect("small preset");
    random_policy(&cfg, 7).expect("policy builds")
}

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("policy_step_small_ctx0");
    group.sample_size(30);
    for mixer in [
        MixerKind::TttMlp,
        MixerKind::TttLinear,
        MixerKind::Gdn,
        MixerKind::KvAttention,
        MixerKind::None,
    ] {
        let mut p = policy(mixer);
        let cfg = p.config().clone();
        let images: Vec<u8> = (0..cfg.frame_len()).map(|i| (i * 31 % 251) as u8).collect();
        let state: Vec<f32> = (0..cfg.state_dim).map(|i| i as f32 * 0.05).collect();
        let shape = [cfg.n_cams, cfg.image_size, cfg.image_size, 3];
        let mut out = vec![0.0f32; cfg.horizon * cfg.action_dim];
        group.bench_function(mixer.name(), |b| {
            b.iter(|| {
                let obs = Observation {
                    images: TensorRef::new(&images, &shape),
                    state: TensorRef::vector(&state),
                    instruction: "put the red part in the left socket",
                    is_first: true,
                    noise: None,
                };
                p.step_into(black_box(&obs), &mut out).expect("step");
                black_box(&out);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
