//! A gated TTT-MLP layer with random weights carries a cue through 256 steps.
//!
//! Four runs see the same stream of random observation tokens; they differ only in a cue
//! added to the tokens of step 0. After each step a fixed probe is read out (an
//! evaluation that does not commit). For a layer with memory the probe's read-out keeps
//! depending on the cue long after it was seen; the `none` mixer forgets at once, and
//! `kv_attention` keeps it at a cost that grows with the context.
#![allow(clippy::print_stdout, clippy::needless_range_loop)]

use std::time::Instant;

use ttt_core::init::{SplitMix64, random_mixer_weights};
use ttt_core::{Gate, Matrix, Mixer, MixerConfig, MixerKind, Pending, TemporalMixer, Weights};

const D: usize = 64;
const HEADS: usize = 4;
const N: usize = 8;
const STEPS: usize = 256;
const CUES: usize = 4;
const REPORT: [usize; 7] = [1, 2, 4, 16, 64, 128, 256];

fn main() -> Result<(), ttt_core::Error> {
    let mut rng = SplitMix64::new(2024);
    let stream: Vec<Matrix> = (0..STEPS)
        .map(|_| Matrix::from_fn(N, D, |_, _| rng.uniform() as f32))
        .collect();
    let cues: Vec<Vec<f32>> = (0..CUES)
        .map(|_| (0..D).map(|_| 2.0 * rng.uniform() as f32).collect())
        .collect();
    let probe = Matrix::from_fn(N, D, |_, _| rng.uniform() as f32);

    println!("TTT demo: d_model {D}, {HEADS} heads, {N} tokens/step, cue only at step 0.");
    println!(
        "Cue spread = mean over cue pairs of |r_a - r_b| / |r|, r = gated read-out of a fixed probe.\n"
    );
    print!("{:<14}", "mixer");
    for t in REPORT {
        print!("{:>10}", format!("t={t}"));
    }
    println!("{:>12}", "µs/step");
    for kind in [
        MixerKind::TttMlp,
        MixerKind::TttLinear,
        MixerKind::Gdn,
        MixerKind::KvAttention,
        MixerKind::None,
    ] {
        let cfg = MixerConfig::new(kind, D, HEADS);
        let w = Weights::new(random_mixer_weights(&cfg, "temporal", 7)?);
        let mixer = w.build(|w| Mixer::load(&cfg, &w.pp("temporal")))?;
        let gate = Gate::new(vec![0.1; D]);
        // readouts[cue][report index]
        let mut readouts = vec![Vec::new(); CUES];
        let start = Instant::now();
        for (c, cue) in cues.iter().enumerate() {
            let mut state = mixer.new_state();
            let mut pending = Pending::new();
            for (t, obs) in stream.iter().enumerate() {
                let mut x = obs.clone();
                if t == 0 {
                    for i in 0..N {
                        for (v, cv) in x.row_mut(i).iter_mut().zip(cue) {
                            *v += cv;
                        }
                    }
                }
                mixer.step(&x, &mut state, &mut pending)?;
                if REPORT.contains(&(t + 1)) {
                    let r = mixer.forward(&probe, &state, &mut pending)?;
                    readouts[c].push(gate.forward(&r)?);
                }
            }
        }
        let us = start.elapsed().as_secs_f64() * 1e6 / (CUES * STEPS) as f64;
        print!("{:<14}", kind.name());
        for k in 0..REPORT.len() {
            let (mut spread, mut pairs) = (0.0, 0);
            for a in 0..CUES {
                for b in a + 1..CUES {
                    let (ra, rb) = (&readouts[a][k], &readouts[b][k]);
                    let diff: f32 = ra
                        .data()
                        .iter()
                        .zip(rb.data())
                        .map(|(x, y)| (x - y) * (x - y))
                        .sum();
                    let norm: f32 = ra.data().iter().map(|x| x * x).sum();
                    spread += (diff / norm.max(1e-30)).sqrt();
                    pairs += 1;
                }
            }
            print!("{:>10.2e}", spread / pairs as f32);
        }
        println!("{us:>12.1}");
    }
    println!(
        "\nA spread that stays well above 0 at t=256 means the read-out still depends on the cue."
    );
    Ok(())
}
