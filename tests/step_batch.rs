//! `Policy::step_batch` steps independent episodes at once as each would step alone: the
//! same chunks and the same states, bit for bit, for every mixer, both `state_advance`
//! rules and an image history, with episodes that start and reset at different steps and
//! take context-only steps of their own; a bad observation anywhere in the batch advances
//! no episode.

use robottt::checkpoint::random_policy;
use robottt::{
    Error, Frame, MixerKind, Observation, Policy, PolicyConfig, StateAdvance, TensorRef,
};

fn policy(mixer: MixerKind, hist_frames: usize, state_advance: StateAdvance) -> Policy {
    let cfg = PolicyConfig {
        hist_frames,
        state_advance,
        // An open gate, so that the temporal branch changes the chunks.
        gate_init: 0.5,
        ..PolicyConfig::preset("tiny", mixer).expect("preset")
    };
    random_policy(&cfg, 3).expect("policy")
}

/// Episode `e`'s frame and proprioception at step `t` (different for every episode).
fn inputs(cfg: &PolicyConfig, e: usize, t: usize) -> (Vec<u8>, Vec<f32>) {
    let img = (0..cfg.n_cams * cfg.image_size * cfg.image_size * 3)
        .map(|i| ((i * 7 + t * 13 + e * 29) % 256) as u8)
        .collect();
    let q = (0..cfg.state_dim)
        .map(|i| ((i + 3 * t + 5 * e) as f32 * 0.37).sin())
        .collect();
    (img, q)
}

fn obs<'a>(cfg: &PolicyConfig, img: &'a [u8], q: &'a [f32], first: bool) -> Observation<'a> {
    Observation {
        images: TensorRef::new(img, &[cfg.n_cams, cfg.image_size, cfg.image_size, 3]),
        state: TensorRef::vector(q),
        instruction: "pick the cube",
        is_first: first,
        noise: None,
    }
}

#[test]
fn a_batch_steps_each_episode_as_it_steps_alone() {
    let cases = [
        (MixerKind::TttMlp, 0, StateAdvance::Last),
        (MixerKind::TttMlp, 0, StateAdvance::First),
        (MixerKind::TttLinear, 0, StateAdvance::Last),
        (MixerKind::Gdn, 0, StateAdvance::First),
        (MixerKind::KvAttention, 0, StateAdvance::Last),
        (MixerKind::None, 1, StateAdvance::Last),
    ];
    for (mixer, hist, advance) in cases {
        let mut batched = policy(mixer, hist, advance);
        let cfg = batched.config().clone();
        let ha = cfg.horizon * cfg.action_dim;
        let b = 3;
        // The reference: one policy per episode, stepped alone with the same noise seed.
        let mut alone: Vec<Policy> = (0..b)
            .map(|e| {
                let mut p = batched.clone();
                p.set_seed(100 + e as u64);
                p
            })
            .collect();
        let mut episodes: Vec<_> = (0..b)
            .map(|e| batched.new_episode(100 + e as u64))
            .collect();
        let mut out = vec![0.0; b * ha];
        let mut want = vec![0.0; ha];
        for t in 0..6 {
            let data: Vec<_> = (0..b).map(|e| inputs(&cfg, e, t)).collect();
            // Episode 1 starts again at step 3; episode 2 starts one step late.
            let first = |e: usize| t == 0 || (e == 1 && t == 3) || (e == 2 && t == 1);
            let batch: Vec<_> = (0..b)
                .map(|e| obs(&cfg, &data[e].0, &data[e].1, first(e)))
                .collect();
            // At step 2 episode 0 takes a context-only step (a video pre-roll) on its own.
            let from = usize::from(t == 2);
            if from == 1 {
                let frame = Frame {
                    images: batch[0].images,
                    instruction: batch[0].instruction,
                    is_first: false,
                };
                batched
                    .observe_context_episode(&mut episodes[0], &frame)
                    .unwrap();
                alone[0].observe_context(&frame).unwrap();
                assert_eq!(episodes[0].context_len(), alone[0].context_len());
            }
            batched
                .step_batch(&mut episodes[from..], &batch[from..], &mut out[from * ha..])
                .unwrap();
            for e in from..b {
                alone[e].step_into(&batch[e], &mut want).unwrap();
                assert_eq!(
                    &out[e * ha..(e + 1) * ha],
                    &want[..],
                    "{mixer}, {advance:?}: episode {e}'s chunk at step {t}"
                );
                assert_eq!(episodes[e].context_len(), alone[e].context_len());
            }
        }
        for e in 0..b {
            // The same state: one more lone step of each from the episode's state agrees.
            let (img, q) = inputs(&cfg, e, 9);
            let o = obs(&cfg, &img, &q, false);
            batched
                .step_batch(&mut episodes[e..=e], &[o], &mut out[..ha])
                .unwrap();
            alone[e].step_into(&o, &mut want).unwrap();
            assert_eq!(&out[..ha], &want[..], "{mixer}: episode {e} after the run");
        }
        // The policy's own episode was never stepped.
        assert_eq!(batched.context_len(), 0);
    }
}

#[test]
fn a_bad_observation_in_a_batch_advances_no_episode() {
    let mut p = policy(MixerKind::TttMlp, 0, StateAdvance::First);
    let cfg = p.config().clone();
    let ha = cfg.horizon * cfg.action_dim;
    let mut episodes: Vec<_> = (0..3).map(|e| p.new_episode(e)).collect();
    let data: Vec<_> = (0..3).map(|e| inputs(&cfg, e, 0)).collect();
    let mut out = vec![0.0; 3 * ha];
    let good: Vec<_> = (0..3)
        .map(|e| obs(&cfg, &data[e].0, &data[e].1, true))
        .collect();
    p.step_batch(&mut episodes, &good, &mut out).unwrap();
    let before: Vec<_> = episodes.iter().map(|e| format!("{e:?}")).collect();
    let mut nan = data[2].1.clone();
    nan[1] = f32::NAN;
    let mut bad = good.clone();
    bad[2] = obs(&cfg, &data[2].0, &nan, false);
    let err = p.step_batch(&mut episodes, &bad, &mut out).unwrap_err();
    assert!(
        matches!(err, Error::Observation { field: "state", .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("observation 2 of the batch"),
        "{err}"
    );
    let after: Vec<_> = episodes.iter().map(|e| format!("{e:?}")).collect();
    assert_eq!(before, after, "a refused batch changed an episode");
    // Mismatched counts and an episode of another policy are errors too.
    assert!(p.step_batch(&mut episodes, &good[..2], &mut out).is_err());
    assert!(p.step_batch(&mut episodes, &good, &mut out[1..]).is_err());
    assert!(p.step_batch(&mut [], &[], &mut []).is_err());
    let other = policy(MixerKind::Gdn, 0, StateAdvance::First);
    let mut foreign = vec![other.new_episode(0)];
    let err = p
        .step_batch(&mut foreign, &good[..1], &mut out[..ha])
        .unwrap_err();
    assert!(err.to_string().contains("another policy"), "{err}");
    assert!(p.reset_episode(&mut foreign[0]).is_err());
    let frame = Frame {
        images: good[0].images,
        instruction: "pick the cube",
        is_first: false,
    };
    assert!(p.observe_context_episode(&mut foreign[0], &frame).is_err());
    p.reset_episode(&mut episodes[0]).unwrap();
    assert_eq!(episodes[0].context_len(), 0);
}
