//! The MCAP episode log: one file per episode, the one format shared by the simulator,
//! the daemon and the trainer (docs/design.md §6, docs/episode-log.md).
//!
//! - [`EpisodeWriter`] writes an episode step by step (zstd chunks of about 256 KiB,
//!   flushed at least once a second of episode time, so a crash loses at most ~1 s).
//! - [`EpisodeReader`] streams the steps back; a file cut off by a crash yields every
//!   complete chunk and reports a [`Truncation`] instead of failing.
//! - [`recover`] rewrites a cut-off file whole (summary, indexes, end magic).
//!
//! Every channel is protobuf with its `FileDescriptorSet` as schema (images as
//! `foxglove.RawImage`), so Foxglove shows the file as is and floats are bit-exact.

mod messages;
pub(crate) mod proto;
mod reader;
mod recover;
mod writer;

use serde::{Deserialize, Serialize};

pub use reader::{EpisodeData, EpisodeReader, Truncation, read_episode};
pub use recover::{RecoverReport, recover};
pub use writer::{EpisodeWriter, WriterOptions};

/// Version of the episode-log layout (channels, schemas, metadata keys) written by
/// this build. Readers refuse files with a larger version.
pub const FORMAT_VERSION: u32 = 1;

/// Name of the MCAP metadata record that describes the episode.
pub const META_RECORD: &str = "robottt.episode";

/// Topic of the proprioception channel.
pub const TOPIC_STATE: &str = "/observation/state";
/// Topic prefix of the camera channels (`/camera/<name>`).
pub const TOPIC_CAMERA_PREFIX: &str = "/camera/";
/// Topic of the action chunk produced at each step.
pub const TOPIC_ACTION_CHUNK: &str = "/action/chunk";
/// Topic of the joint target actually sent at each step.
pub const TOPIC_ACTION_APPLIED: &str = "/action/applied";
/// Topic of the per-step flags (written last in each step).
pub const TOPIC_STEP: &str = "/step";
/// Topic of the policy latency (daemon only).
pub const TOPIC_LATENCY: &str = "/policy/latency";

/// Bounds on every length read from a log (and accepted by the writer): they guard the
/// reader against out-of-memory from crafted files.
pub mod limits {
    /// Most cameras in an episode.
    pub const MAX_CAMERAS: usize = 16;
    /// Largest state or action dimension.
    pub const MAX_DIM: usize = 256;
    /// Longest action chunk (steps).
    pub const MAX_HORIZON: usize = 1024;
    /// Largest image width or height, in pixels.
    pub const MAX_IMAGE_SIDE: usize = 4096;
    /// Longest metadata string (instruction, task, robot), in bytes.
    pub const MAX_STRING: usize = 64 * 1024;
    /// Longest camera name, in bytes.
    pub const MAX_CAMERA_NAME: usize = 64;
    /// Longest `continues_file` name, bytes (a Linux file name).
    pub const MAX_FILE_NAME: usize = 255;
    /// Largest MCAP record (compressed or decompressed chunk) the reader accepts, in bytes.
    pub const MAX_RECORD: usize = 256 * 1024 * 1024;
    /// Largest chunk size the writer may be configured with, in bytes.
    pub const MAX_CHUNK_SIZE: u64 = 64 * 1024 * 1024;
}

/// Who produced a step's action (the `/step` channel's `source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum Source {
    /// A scripted expert or a teleoperator (code 0).
    #[default]
    Expert = 0,
    /// The policy itself (code 1).
    Policy = 1,
    /// A correction of a policy rollout, e.g. DAgger (code 2).
    Correction = 2,
    /// A frame of a human video, observation only (code 3).
    HumanVideo = 3,
}

impl Source {
    /// All sources, indexed by code (the order of Python's `robottt.data.SOURCES`).
    pub const ALL: [Source; 4] = [
        Source::Expert,
        Source::Policy,
        Source::Correction,
        Source::HumanVideo,
    ];

    /// The numeric code (0..=3).
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The source with code `code`, if any.
    pub fn from_code(code: u64) -> Option<Source> {
        usize::try_from(code)
            .ok()
            .and_then(|c| Self::ALL.get(c).copied())
    }

    /// The lower-case name (`expert`, `policy`, `correction`, `human_video`).
    pub fn name(self) -> &'static str {
        match self {
            Source::Expert => "expert",
            Source::Policy => "policy",
            Source::Correction => "correction",
            Source::HumanVideo => "human_video",
        }
    }
}

/// Per-step flags (the `/step` channel).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StepFlags {
    /// Episode start: the policy's state resets here.
    pub is_first: bool,
    /// The step only conditions the policy (no state, no action), e.g. a human-video frame.
    pub context_only: bool,
    /// The step's action chunk is a training target.
    pub supervise: bool,
}

/// What an episode log is about: written as the `robottt.episode` metadata record.
///
/// Dimensions fixed here bound every message of the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Robot name, e.g. `yam-bimanual`.
    pub robot: String,
    /// Task name, e.g. `reach-cued`.
    pub task: String,
    /// Language instruction, constant for the episode (UTF-8).
    pub instruction: String,
    /// Seed of the episode (simulator or policy RNG).
    pub seed: u64,
    /// Control rate in Hz.
    pub fps: f64,
    /// Camera names, in the order of [`StepRecord::images`]; topics `/camera/<name>`.
    pub camera_names: Vec<String>,
    /// Image height in pixels (every camera).
    pub image_height: u32,
    /// Image width in pixels (every camera).
    pub image_width: u32,
    /// Proprioception dimension (14 for bimanual YAM).
    pub state_dim: u32,
    /// Action dimension (14 for bimanual YAM).
    pub action_dim: u32,
    /// Steps per action chunk H on `/action/chunk`; 0 when no chunks are logged.
    pub action_horizon: u32,
    /// The log this file continues after a daemon restart (`robottt-serve --state-dir`,
    /// docs/serve.md "Crash-resume"); `None` for a file that starts its episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continues: Option<Continuation>,
}

/// Where a continued episode's earlier steps are: keys `continues_file` and
/// `continues_from_step` of the `robottt.episode` record.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Continuation {
    /// The earlier file's name (in the same folder).
    pub file: String,
    /// The episode step this file's first step is (the earlier file holds the steps before).
    pub from_step: u64,
}

/// How an episode ended, known only at its end: written by [`EpisodeWriter::finish`]
/// as a second `robottt.episode` metadata record (the last one wins).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Outcome {
    /// Whether the task succeeded; `None` when unknown (e.g. a teleop session).
    pub success: Option<bool>,
    /// Task stages completed.
    pub stages_completed: u32,
}

/// One camera frame given to the writer: rgb8, row-major, `height × width × 3` bytes.
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixels, `height × width × 3` bytes (R, G, B).
    pub rgb: &'a [u8],
}

/// One control step given to [`EpisodeWriter::write_step`]; it borrows everything.
#[derive(Debug, Clone, Copy)]
pub struct StepRecord<'a> {
    /// Step time in ns (the MCAP `log_time`); never decreases within an episode.
    pub stamp_ns: u64,
    /// Proprioception q_t, `state_dim` values: joint positions in rad, grippers in [0, 1]
    /// (zeros on context-only steps).
    pub state: &'a [f32],
    /// One frame per camera, in `camera_names` order.
    pub images: &'a [ImageRef<'a>],
    /// The action chunk produced at this step, `action_horizon × action_dim` values,
    /// row-major, absolute joint targets in rad (grippers in [0, 1]).
    pub action_chunk: Option<&'a [f32]>,
    /// The joint target actually sent, after limits, `action_dim` values (rad, grippers
    /// in [0, 1]).
    pub action_applied: Option<&'a [f32]>,
    /// Flags of the step.
    pub flags: StepFlags,
    /// Who produced the action.
    pub source: Source,
    /// Task stage at this step.
    pub stage: i32,
    /// Policy latency in ns (daemon only).
    pub latency_ns: Option<u64>,
}

/// One control step read back by [`EpisodeReader`] (owned).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Step index t, from 0.
    pub index: u64,
    /// Step time in ns.
    pub stamp_ns: u64,
    /// Proprioception, `state_dim` values (rad, grippers in [0, 1]).
    pub state: Vec<f32>,
    /// Frames of all cameras, `n_cams × height × width × 3` bytes, rgb8.
    pub images: Vec<u8>,
    /// Action chunk, `action_horizon × action_dim` values (rad), if logged.
    pub action_chunk: Option<Vec<f32>>,
    /// Applied joint target, `action_dim` values (rad), if logged.
    pub action_applied: Option<Vec<f32>>,
    /// Flags.
    pub flags: StepFlags,
    /// Who produced the action.
    pub source: Source,
    /// Task stage.
    pub stage: i32,
    /// Policy latency in ns, if logged.
    pub latency_ns: Option<u64>,
}
