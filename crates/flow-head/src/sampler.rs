//! The Euler sampler of flow matching (docs/design.md §3.6; convention as GR00T: τ = 0 is noise,
//! τ = 1 is data): `x_0 = ε`, then for `k = 0 … K−1` at `τ = k/K`, `x ← x + v(x, τ)/K`.
//!
//! Every evaluation of a step runs the temporal branches from the same state `W_t`, each
//! into the same per-block [`Pending`] (overwritten); after the loop the pendings hold
//! the *last* evaluation's update, which the caller commits (docs/design.md §3.4). With a
//! `spare` set of pendings the first evaluation (τ = 0) writes into `pendings` and the
//! others into `spare`, so `pendings` hold the first one's update (`state_advance =
//! "first"`, docs/model.md).
//!
//! The noise comes from the caller (parity tests) or from [`NoiseRng`]: splitmix64
//! (ttt-core's [`SplitMix64`]) with the Box–Muller transform. We use our own few lines
//! instead of `rand`/`rand_distr` so that a seed gives the same noise on every platform
//! and across dependency upgrades (a logged episode replays exactly), with no extra crate.

use ttt_core::init::SplitMix64;
use ttt_core::{KvCache, Matrix, MixerState, Pending};

use crate::error::{Error, Result};
use crate::head::{BatchEpisode, BatchScratch, EvalScratch, FlowHead, TimeCond};

/// The evaluation times `τ_k = k/K`, `k = 0 … K−1` (rounded to f32 from f64, as PyTorch
/// fills a float32 tensor from a Python float).
pub fn euler_taus(k: usize) -> Vec<f32> {
    (0..k).map(|i| (i as f64 / k as f64) as f32).collect()
}

/// Standard normal noise from a seed: splitmix64 + Box–Muller (two normals per pair of
/// uniforms; the spare one is kept for the next draw).
#[derive(Debug, Clone)]
pub struct NoiseRng {
    bits: SplitMix64,
    spare: Option<f64>,
}

impl NoiseRng {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            bits: SplitMix64::new(seed),
            spare: None,
        }
    }

    /// The generator's whole state: the splitmix64 word and the spare normal draw, so that
    /// [`NoiseRng::from_state`] continues the same stream (crash-resume, docs/serve.md).
    pub fn state(&self) -> (u64, Option<f64>) {
        (self.bits.state(), self.spare)
    }

    /// The generator in a [`NoiseRng::state`].
    pub fn from_state(bits: u64, spare: Option<f64>) -> Self {
        Self {
            bits: SplitMix64::new(bits),
            spare,
        }
    }

    /// Uniform in (0, 1].
    fn open_unit(&mut self) -> f64 {
        ((self.bits.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    /// One draw of N(0, 1).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let (u1, u2) = (self.open_unit(), self.open_unit());
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }

    /// Fills `out` with N(0, 1) draws.
    pub fn fill(&mut self, out: &mut [f32]) {
        for v in out {
            *v = self.normal() as f32;
        }
    }
}

/// Integrates the head from `x` (the noise x_0, overwritten with x_1, the chunk in
/// normalized units) through one evaluation per entry of `conds` (τ = k/K).
///
/// # Shapes: state_token [D], x [H, A], cross per block [m, D] → x [H, A]
#[allow(clippy::too_many_arguments)]
pub fn sample(
    head: &FlowHead,
    state_token: &[f32],
    x: &mut Matrix,
    conds: &[TimeCond],
    cross: &[KvCache],
    states: &[MixerState],
    pendings: &mut [Pending],
    mut spare: Option<&mut [Pending]>,
    scratch: &mut EvalScratch,
) -> Result<()> {
    let inv_k = euler_steps(conds)?;
    for (i, tc) in conds.iter().enumerate() {
        let into: &mut [Pending] = match spare.as_deref_mut() {
            Some(s) if i > 0 => s,
            _ => &mut *pendings,
        };
        let v = head.evaluate(Some((state_token, x)), tc, cross, states, into, scratch)?;
        // x ← x + v / K (division first, as the PyTorch reference computes it).
        for (xi, a) in x.data_mut().iter_mut().zip(v.data()) {
            *xi += a / inv_k;
        }
    }
    Ok(())
}

/// K as f32, refusing K = 0.
fn euler_steps(conds: &[TimeCond]) -> Result<f32> {
    if conds.is_empty() {
        return Err(Error::Input {
            field: "conds",
            expected: "at least one Euler step".into(),
            got: "0".into(),
        });
    }
    Ok(conds.len() as f32)
}

/// [`sample`] for independent episodes at once ([`FlowHead::evaluate_batch`]): each
/// episode's `x` goes from its noise x_0 to its chunk, as [`sample`] takes it alone. With
/// `spare` (`state_advance = "first"`) the first evaluation's updates go to `pendings` and
/// the others' to each episode's `spare`.
///
/// # Shapes: per episode state token [D], x [H, A] → x [H, A]
pub fn sample_batch(
    head: &FlowHead,
    episodes: &mut [BatchEpisode<'_>],
    conds: &[TimeCond],
    spare: bool,
    scratch: &mut BatchScratch,
) -> Result<()> {
    let inv_k = euler_steps(conds)?;
    for (i, tc) in conds.iter().enumerate() {
        let v = head.evaluate_batch(episodes, tc, spare && i > 0, scratch)?;
        let hz = v.rows() / episodes.len();
        for (b, e) in episodes.iter_mut().enumerate() {
            let rows = &v.data()[b * hz * v.cols()..(b + 1) * hz * v.cols()];
            // x ← x + v / K, as `sample` computes it.
            for (xi, a) in e.x.data_mut().iter_mut().zip(rows) {
                *xi += a / inv_k;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taus_run_from_noise_towards_data() {
        assert_eq!(euler_taus(4), vec![0.0, 0.25, 0.5, 0.75]);
        assert_eq!(euler_taus(1), vec![0.0]);
        assert!(euler_taus(0).is_empty());
    }

    #[test]
    fn noise_is_seeded_and_standard_normal() {
        let mut a = NoiseRng::new(7);
        let mut b = NoiseRng::new(7);
        // A generator rebuilt from another's state continues its stream, spare included.
        let mut probe = NoiseRng::new(3);
        probe.normal();
        let (bits, spare) = probe.state();
        assert!(spare.is_some());
        let mut resumed = NoiseRng::from_state(bits, spare);
        for _ in 0..5 {
            assert_eq!(probe.normal().to_bits(), resumed.normal().to_bits());
        }
        let mut c = NoiseRng::new(8);
        let (mut xa, mut xb, mut xc) = (vec![0.0; 64], vec![0.0; 64], vec![0.0; 64]);
        a.fill(&mut xa);
        b.fill(&mut xb);
        c.fill(&mut xc);
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
        let mut r = NoiseRng::new(1);
        let n = 200_000;
        let draws: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = draws.iter().sum::<f64>() / n as f64;
        let var = draws.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let within1 = draws.iter().filter(|x| x.abs() < 1.0).count() as f64 / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
        assert!((within1 - 0.6827).abs() < 0.01, "P(|z|<1) {within1}");
    }
}
