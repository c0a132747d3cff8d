//! What answers an observation: a loaded [`robottt::Policy`], or the null policy (a
//! hold-position chunk, no model) used by the transport bench. One adapter so the
//! daemon loop does not care which.

use std::path::Path;

use robot_io::log::EpisodeReader;
use robot_io::payload::ObservationSpec;
use robottt::{Frame, Observation, Policy, TensorRef};

use crate::error::{Error, Result};

/// The shapes the daemon serves.
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    /// What an observation must look like.
    pub spec: ObservationSpec,
    /// Chunk length H.
    pub horizon: usize,
    /// Action dimension A.
    pub action_dim: usize,
    /// Camera names, in image order (log topics `/camera/<name>`).
    pub camera_names: Vec<String>,
}

/// An observation's camera images, uint8 `(H, W, 3)` at the served size, in the policy's
/// camera order: the iceoryx2 payload as it lies in shared memory, or an openpi frame's
/// arrays where msgpack put them. Only a checkpoint needs them in one buffer, so the
/// gather happens there (docs/robots.md "Cameras").
#[derive(Debug, Clone, Copy)]
pub enum Images<'a> {
    /// `[n_cams, H, W, 3]`, contiguous.
    Packed(&'a [u8]),
    /// One `[H, W, 3]` slice per camera.
    Cameras(&'a [&'a [u8]]),
}

impl<'a> Images<'a> {
    /// Bytes in all.
    pub fn len(&self) -> usize {
        match self {
            Images::Packed(b) => b.len(),
            Images::Cameras(c) => c.iter().map(|b| b.len()).sum(),
        }
    }

    /// Whether there are no bytes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The length to check against a payload of `n_cams` cameras: [`Images::len`], or
    /// `usize::MAX` (no payload's) when per-camera images are not one per camera, all
    /// of one size.
    pub fn payload_len(&self, n_cams: usize) -> usize {
        match self {
            Images::Cameras(c)
                if c.len() != n_cams || c.windows(2).any(|w| w[0].len() != w[1].len()) =>
            {
                usize::MAX
            }
            _ => self.len(),
        }
    }

    /// Appends the images, packed, to `out`.
    pub fn extend_into(&self, out: &mut Vec<u8>) {
        match self {
            Images::Packed(b) => out.extend_from_slice(b),
            Images::Cameras(c) => c.iter().for_each(|b| out.extend_from_slice(b)),
        }
    }

    /// The images in one buffer: the packed one itself, or the cameras gathered into `buf`.
    pub fn packed<'b>(&self, buf: &'b mut Vec<u8>) -> &'b [u8]
    where
        'a: 'b,
    {
        match *self {
            Images::Packed(b) => b,
            Images::Cameras(_) => {
                buf.clear();
                self.extend_into(buf);
                buf
            }
        }
    }
}

/// A policy or the null policy. `Clone` copies the weights with the state: the engine
/// keeps both in one `Policy` (see [`Engine::fork`]).
#[derive(Clone)]
pub enum Engine {
    /// A checkpoint.
    Policy {
        /// The engine (boxed: it is large).
        policy: Box<Policy>,
        /// The instruction of every step.
        instruction: String,
        /// The default noise seed (`--seed`): an episode reset without a seed of its own
        /// draws from it.
        seed: u64,
        /// The current episode's noise seed, applied at start, at every `is_first` step
        /// and at every reset; a reset sets it to its own seed or back to `seed`.
        episode_seed: u64,
        /// Per-camera images gathered into the policy's `[n_cams, H, W, 3]`.
        packed: Vec<u8>,
    },
    /// Answers the observed state (when it has the action's dimension) or zeros.
    Null {
        /// Shapes.
        shape: Shape,
        /// Steps since the last reset.
        context_len: u64,
        /// The instruction (logged; the null policy does not read it).
        instruction: String,
    },
}

impl Engine {
    /// Loads a checkpoint; `instruction` overrides the checkpoint's.
    pub fn load(path: &Path, instruction: Option<String>, seed: u64) -> Result<Self> {
        let mut policy = Policy::load(path)?;
        policy.set_seed(seed);
        let instruction = instruction
            .or_else(|| policy.metadata().instruction.clone())
            .unwrap_or_default();
        Ok(Engine::Policy {
            policy: Box::new(policy),
            instruction,
            seed,
            episode_seed: seed,
            packed: Vec::new(),
        })
    }

    /// The null policy of these shapes.
    pub fn null(shape: Shape) -> Self {
        Engine::Null {
            shape,
            context_len: 0,
            instruction: String::new(),
        }
    }

    /// The same weights at an episode's start (W0, the default seed): a copy, since the
    /// engine keeps weights and state together. One per openpi connection.
    pub fn fork(&self) -> Result<Self> {
        let mut e = self.clone();
        e.reset(None)?;
        Ok(e)
    }

    /// Sets λ of the policy's state decay (`Policy::set_state_decay`); the null policy has
    /// no state, so only 0 is accepted for it.
    pub fn set_state_decay(&mut self, lambda: f32) -> Result<()> {
        match self {
            Engine::Policy { policy, .. } => Ok(policy.set_state_decay(lambda)?),
            Engine::Null { .. } if lambda == 0.0 => Ok(()),
            Engine::Null { .. } => Err(Error::Config(
                "--state-decay needs a checkpoint: the null policy has no state".into(),
            )),
        }
    }

    /// Sets the thread count of the policy's products (`Policy::set_threads`); the null
    /// policy computes nothing, so only 1 is accepted for it.
    pub fn set_threads(&mut self, n: usize) -> Result<()> {
        match self {
            Engine::Policy { policy, .. } => Ok(policy.set_threads(n)?),
            Engine::Null { .. } if n == 1 => Ok(()),
            Engine::Null { .. } => Err(Error::Config(
                "--threads needs a checkpoint: the null policy computes nothing".into(),
            )),
        }
    }

    /// Sets the instruction of the following steps (an openpi episode's prompt).
    pub fn set_instruction(&mut self, text: &str) {
        match self {
            Engine::Policy { instruction, .. } | Engine::Null { instruction, .. } => {
                if instruction != text {
                    text.clone_into(instruction);
                }
            }
        }
    }

    /// `"checkpoint"` or `"null"`.
    pub fn kind(&self) -> &'static str {
        match self {
            Engine::Policy { .. } => "checkpoint",
            Engine::Null { .. } => "null",
        }
    }

    /// The instruction (empty for the null policy unless set).
    pub fn instruction(&self) -> &str {
        match self {
            Engine::Policy { instruction, .. } | Engine::Null { instruction, .. } => instruction,
        }
    }

    /// The shapes served.
    pub fn shape(&self) -> Shape {
        match self {
            Engine::Policy { policy, .. } => {
                let c = policy.config();
                Shape {
                    spec: ObservationSpec {
                        state_dim: c.state_dim as u32,
                        n_cams: c.n_cams as u32,
                        height: c.image_size as u32,
                        width: c.image_size as u32,
                    },
                    horizon: c.horizon,
                    action_dim: c.action_dim,
                    camera_names: policy.metadata().camera_names.clone(),
                }
            }
            Engine::Null { shape, .. } => shape.clone(),
        }
    }

    /// One control step into `out` (`horizon × action_dim`). The caller has checked the
    /// shapes and that the state is finite.
    pub fn step(
        &mut self,
        images: Images<'_>,
        state: &[f32],
        is_first: bool,
        out: &mut [f32],
    ) -> Result<()> {
        match self {
            Engine::Policy {
                policy,
                instruction,
                episode_seed,
                packed,
                ..
            } => {
                let images = images.packed(packed);
                if is_first {
                    // The episode's noise stream from its start, whoever marks the start.
                    policy.set_seed(*episode_seed);
                }
                let c = policy.config();
                let shape = [c.n_cams, c.image_size, c.image_size, 3];
                let obs = Observation {
                    images: TensorRef::new(images, &shape),
                    state: TensorRef::vector(state),
                    instruction,
                    is_first,
                    noise: None,
                };
                Ok(policy.step_into(&obs, out)?)
            }
            Engine::Null {
                shape, context_len, ..
            } => {
                if is_first {
                    *context_len = 0;
                }
                *context_len += 1;
                let a = shape.action_dim;
                for row in out.chunks_exact_mut(a.max(1)) {
                    if state.len() == a {
                        row.copy_from_slice(state);
                    } else {
                        row.fill(0.0);
                    }
                }
                Ok(())
            }
        }
    }

    /// A context-only step (images only): the state advances, no action.
    pub fn observe_context(&mut self, images: Images<'_>, is_first: bool) -> Result<()> {
        match self {
            Engine::Policy {
                policy,
                instruction,
                episode_seed,
                packed,
                ..
            } => {
                let images = images.packed(packed);
                if is_first {
                    policy.set_seed(*episode_seed);
                }
                let c = policy.config();
                let shape = [c.n_cams, c.image_size, c.image_size, 3];
                policy
                    .observe_context(&Frame {
                        images: TensorRef::new(images, &shape),
                        instruction,
                        is_first,
                    })
                    .map_err(Error::from)
            }
            Engine::Null { context_len, .. } => {
                if is_first {
                    *context_len = 0;
                }
                *context_len += 1;
                Ok(())
            }
        }
    }

    /// The current episode's noise seed (None for the null policy, which draws none).
    pub fn episode_seed(&self) -> Option<u64> {
        match self {
            Engine::Policy { episode_seed, .. } => Some(*episode_seed),
            Engine::Null { .. } => None,
        }
    }

    /// Forgets the episode and reseeds the noise with `episode_seed`, or with the default
    /// seed when `None`; that seed stays the episode's (its `is_first` steps reseed with
    /// it) until the next reset. With the reseeding at every `is_first` step, an episode
    /// is reproducible from the checkpoint, the seed and its observations.
    pub fn reset(&mut self, seed_for_episode: Option<u64>) -> Result<()> {
        match self {
            Engine::Policy {
                policy,
                seed,
                episode_seed,
                ..
            } => {
                policy.reset()?;
                *episode_seed = seed_for_episode.unwrap_or(*seed);
                policy.set_seed(*episode_seed);
                Ok(())
            }
            Engine::Null { context_len, .. } => {
                *context_len = 0;
                Ok(())
            }
        }
    }

    /// Steps since the last reset.
    pub fn context_len(&self) -> u64 {
        match self {
            Engine::Policy { policy, .. } => policy.context_len(),
            Engine::Null { context_len, .. } => *context_len,
        }
    }

    /// Feeds every complete step of an MCAP episode log through `observe_context` (no
    /// reset: the context extends the current episode). Returns the steps fed.
    pub fn load_context(&mut self, path: &Path) -> Result<u64> {
        let shape = self.shape();
        let context = |reason: String| Error::Context {
            path: path.to_path_buf(),
            reason,
        };
        let mut reader = EpisodeReader::open(path).map_err(|e| context(e.to_string()))?;
        let m = reader.meta().clone();
        let got = (m.camera_names.len(), m.image_height, m.image_width);
        let want = (
            shape.spec.n_cams as usize,
            shape.spec.height,
            shape.spec.width,
        );
        if got != want {
            return Err(context(format!(
                "{} camera(s) of {}x{}, the policy takes {} of {}x{}",
                got.0, got.2, got.1, want.0, want.2, want.1
            )));
        }
        let mut fed = 0u64;
        loop {
            let step = match reader.next_step() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(e) => {
                    return Err(context(format!("after {fed} steps fed: {e}")));
                }
            };
            self.observe_context(Images::Packed(&step.images), false)
                .map_err(|e| context(format!("step {}: {e}", step.index)))?;
            fed += 1;
        }
        Ok(fed)
    }

    /// The temporal state as bytes (`Policy::state`).
    pub fn snapshot(&self) -> Result<Vec<u8>> {
        match self {
            Engine::Policy { policy, .. } => Ok(policy.state()),
            Engine::Null { .. } => Err(Error::Control(
                "the null policy has no state to snapshot".into(),
            )),
        }
    }

    /// The episode seed and the noise generator's state (crash-resume); `None` for the
    /// null policy.
    pub fn noise(&self) -> Option<(u64, (u64, Option<f64>))> {
        match self {
            Engine::Policy {
                policy,
                episode_seed,
                ..
            } => Some((*episode_seed, policy.noise_state())),
            Engine::Null { .. } => None,
        }
    }

    /// Sets what [`Engine::noise`] returned (the null policy has none to set).
    pub fn set_noise(&mut self, seed_of_episode: u64, bits: u64, spare: Option<f64>) {
        if let Engine::Policy {
            policy,
            episode_seed,
            ..
        } = self
        {
            *episode_seed = seed_of_episode;
            policy.set_noise_state(bits, spare);
        }
    }

    /// Restores a [`Engine::snapshot`].
    pub fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        match self {
            Engine::Policy { policy, .. } => Ok(policy.restore(bytes)?),
            Engine::Null { .. } => Err(Error::Control(
                "the null policy has no state to restore".into(),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_pack_only_when_they_are_per_camera() {
        let whole = [1u8, 2, 3, 4, 5, 6];
        let mut buf = Vec::new();
        let packed = Images::Packed(&whole);
        assert_eq!(packed.packed(&mut buf).as_ptr(), whole.as_ptr());
        assert!(buf.is_empty() && packed.payload_len(1) == 6 && packed.len() == 6);
        let (a, b) = whole.split_at(3);
        let cams = [b, a];
        let per_cam = Images::Cameras(&cams);
        assert_eq!(per_cam.packed(&mut buf), &[4, 5, 6, 1, 2, 3]);
        assert!(per_cam.payload_len(2) == 6 && per_cam.len() == 6);
        assert_eq!(per_cam.payload_len(3), usize::MAX);
        let uneven = [&whole[..2], &whole[2..]];
        assert_eq!(Images::Cameras(&uneven).payload_len(2), usize::MAX);
        let mut log = vec![9];
        per_cam.extend_into(&mut log);
        assert_eq!(log, [9, 4, 5, 6, 1, 2, 3]);
    }
}
