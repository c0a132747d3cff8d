//! Products split across two threads (`Policy::set_threads`) give the same chunks, bit for
//! bit, as one thread (faer splits a product by output columns, never along k). Its own
//! test binary: the thread count is process-wide.

use robottt::checkpoint::random_policy;
use robottt::{MixerKind, Observation, PolicyConfig, TensorRef};

#[test]
fn two_threads_step_as_one_thread_does() {
    // `small`: its VL encoder's products are above the size that is split at all.
    let cfg = PolicyConfig {
        gate_init: 0.5,
        ..PolicyConfig::preset("small", MixerKind::TttMlp).expect("preset")
    };
    let base = random_policy(&cfg, 5).expect("policy");
    let run = |threads: usize| {
        let mut p = base.clone();
        p.set_threads(threads).expect("threads");
        assert_eq!(p.threads(), threads);
        let shape = [cfg.n_cams, cfg.image_size, cfg.image_size, 3];
        let mut out = Vec::new();
        for t in 0..4 {
            let img: Vec<u8> = (0..cfg.frame_len())
                .map(|i| ((i * 7 + t * 31) % 251) as u8)
                .collect();
            let q: Vec<f32> = (0..cfg.state_dim).map(|i| (i + t) as f32 * 0.1).collect();
            let o = Observation {
                images: TensorRef::new(&img, &shape),
                state: TensorRef::vector(&q),
                instruction: "pick",
                is_first: t == 0,
                noise: None,
            };
            out.extend(p.step(&o).expect("step").values);
        }
        out
    };
    let one = run(1);
    let two = run(2);
    assert_eq!(one, two, "two threads changed the chunks");
    let mut p = base.clone();
    assert!(p.set_threads(0).is_err());
    assert!(p.set_threads(1025).is_err());
}
