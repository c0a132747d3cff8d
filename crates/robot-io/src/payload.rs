//! The iceoryx2 payload types shared by `robottt-serve` and its clients (docs/design.md §6,
//! docs/wire-format.md). Every type is `#[repr(C)]` with explicit padding and a fixed
//! `type_name`, so another process — Rust, or Python through `ctypes` — sees the same
//! layout and passes iceoryx2's type check.
//!
//! Everything read from shared memory is untrusted: [`ObservationHeader::validate`] and
//! [`ActionHeader::validate`] check every length before a slice is taken, and return a
//! [`Reason`] code that the daemon sends back in a hold action.

#[cfg(feature = "ipc")]
use iceoryx2::prelude::ZeroCopySend;

use crate::clock::Clock;

/// Most state values an observation carries (the 14-D bimanual YAM uses 14).
pub const STATE_CAPACITY: usize = 32;
/// Most cameras in an observation.
pub const MAX_CAMERAS: u32 = 8;
/// Largest image side, pixels.
pub const MAX_IMAGE_SIDE: u32 = 1024;
/// Longest action chunk, steps.
pub const MAX_HORIZON: u32 = 256;
/// Largest action dimension.
pub const MAX_ACTION_DIM: u32 = 64;
/// Longest path or message in a control request or response, bytes (UTF-8).
pub const TEXT_CAPACITY: usize = 256;

/// `ObservationHeader::flags` bit: the episode starts here (the policy resets).
pub const FLAG_IS_FIRST: u32 = 1 << 0;
/// `ObservationHeader::flags` bit: observe only (advance the state, no action wanted).
pub const FLAG_CONTEXT_ONLY: u32 = 1 << 1;
/// All defined observation flag bits.
pub const FLAGS_KNOWN: u32 = FLAG_IS_FIRST | FLAG_CONTEXT_ONLY;

/// `ControlRequest::flags` bit: `seed` holds the episode's noise seed (reset only).
pub const CONTROL_FLAG_SEED: u32 = 1 << 0;
/// All defined control request flag bits.
pub const CONTROL_FLAGS_KNOWN: u32 = CONTROL_FLAG_SEED;

/// Why an action is a hold (or why a message was refused). `u32` on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Reason {
    /// Nothing wrong.
    Ok = 0,
    /// The observation is older than the configured maximum age.
    Stale = 1,
    /// `state_dim` is over [`STATE_CAPACITY`].
    StateDimOverCapacity = 2,
    /// `state_dim` differs from the policy's.
    StateDimMismatch = 3,
    /// `n_cams`, `height` or `width` is zero or over its bound.
    ImageShapeOutOfBounds = 4,
    /// The camera count or image size differs from the policy's.
    ImageShapeMismatch = 5,
    /// The payload length is not `n_cams × height × width × 3`.
    PayloadLengthMismatch = 6,
    /// A state value is NaN or infinite.
    NonFiniteState = 7,
    /// Unknown flag bits are set.
    UnknownFlags = 8,
    /// The sequence number did not increase.
    OutOfOrder = 9,
    /// The policy failed on this observation.
    PolicyError = 10,
    /// No policy is loaded.
    NotReady = 11,
    /// An action header's horizon or dimension is out of bounds, or its payload length
    /// is not `horizon × action_dim`.
    ActionShapeInvalid = 12,
    /// The status field holds an unknown value.
    UnknownStatus = 13,
    /// A newer acting observation was already waiting when this one's turn came: it was
    /// answered without a step (the daemon serves the newest; docs/serve.md).
    Skipped = 14,
}

impl Reason {
    /// The wire code.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// Every reason, in code order.
    pub const ALL: [Reason; 15] = {
        use Reason::*;
        [
            Ok,
            Stale,
            StateDimOverCapacity,
            StateDimMismatch,
            ImageShapeOutOfBounds,
            ImageShapeMismatch,
            PayloadLengthMismatch,
            NonFiniteState,
            UnknownFlags,
            OutOfOrder,
            PolicyError,
            NotReady,
            ActionShapeInvalid,
            UnknownStatus,
            Skipped,
        ]
    };

    /// The reason of a wire code; `None` for an unknown one.
    pub fn from_code(code: u32) -> Option<Reason> {
        Self::ALL.into_iter().find(|r| r.code() == code)
    }

    /// The reason's identifier in snake case (`state_dim_mismatch`), as clients name it.
    pub fn name(self) -> &'static str {
        match self {
            Reason::Ok => "ok",
            Reason::Stale => "stale",
            Reason::StateDimOverCapacity => "state_dim_over_capacity",
            Reason::StateDimMismatch => "state_dim_mismatch",
            Reason::ImageShapeOutOfBounds => "image_shape_out_of_bounds",
            Reason::ImageShapeMismatch => "image_shape_mismatch",
            Reason::PayloadLengthMismatch => "payload_length_mismatch",
            Reason::NonFiniteState => "non_finite_state",
            Reason::UnknownFlags => "unknown_flags",
            Reason::OutOfOrder => "out_of_order",
            Reason::PolicyError => "policy_error",
            Reason::NotReady => "not_ready",
            Reason::ActionShapeInvalid => "action_shape_invalid",
            Reason::UnknownStatus => "unknown_status",
            Reason::Skipped => "skipped",
        }
    }
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text = match self {
            Reason::Ok => "ok",
            Reason::Stale => "observation is stale",
            Reason::StateDimOverCapacity => "state_dim is over the header's capacity",
            Reason::StateDimMismatch => "state_dim differs from the policy's",
            Reason::ImageShapeOutOfBounds => "camera count or image size is zero or over its bound",
            Reason::ImageShapeMismatch => "camera count or image size differs from the policy's",
            Reason::PayloadLengthMismatch => "payload length is not n_cams x height x width x 3",
            Reason::NonFiniteState => "state has NaN or infinite values",
            Reason::UnknownFlags => "unknown flag bits are set",
            Reason::OutOfOrder => "sequence number did not increase",
            Reason::PolicyError => "the policy failed",
            Reason::NotReady => "no policy is loaded",
            Reason::ActionShapeInvalid => "action shape or payload length is invalid",
            Reason::UnknownStatus => "unknown status or reason code",
            Reason::Skipped => "a newer observation was waiting: not stepped",
        };
        write!(f, "{text} (reason {})", self.code())
    }
}

impl std::error::Error for Reason {}

/// What the daemon expects of an observation (from the policy's config).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObservationSpec {
    /// State dimension.
    pub state_dim: u32,
    /// Camera count.
    pub n_cams: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Image width, pixels.
    pub width: u32,
}

impl ObservationSpec {
    /// Payload bytes of one observation: `n_cams × height × width × 3` (saturating).
    pub fn payload_len(&self) -> usize {
        (self.n_cams as usize)
            .saturating_mul(self.height as usize)
            .saturating_mul(self.width as usize)
            .saturating_mul(3)
    }
}

/// User header of `robottt/<robot>/observation`; the payload is `[u8]`, the images of
/// all cameras, `n_cams × height × width × 3` bytes (rgb8, row-major, camera-major).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("robottt::ObservationHeader")
)]
#[repr(C)]
pub struct ObservationHeader {
    /// Sequence number, increasing by one per observation of the publisher.
    pub seq: u64,
    /// Time the observation was taken, ns on the publisher's clock (the daemon and the
    /// robot share a monotonic clock on one machine).
    pub stamp_ns: u64,
    /// Episode identifier chosen by the publisher.
    pub episode_id: u64,
    /// Bit set of `FLAG_*`.
    pub flags: u32,
    /// Valid entries of `state`.
    pub state_dim: u32,
    /// Proprioception q_t: joint positions in rad, grippers in [0, 1]; entries past
    /// `state_dim` are ignored.
    pub state: [f32; STATE_CAPACITY],
    /// Cameras in the payload.
    pub n_cams: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Padding to a multiple of 8 bytes; write 0.
    pub reserved: u32,
}

impl Default for ObservationHeader {
    fn default() -> Self {
        Self {
            seq: 0,
            stamp_ns: 0,
            episode_id: 0,
            flags: 0,
            state_dim: 0,
            state: [0.0; STATE_CAPACITY],
            n_cams: 0,
            height: 0,
            width: 0,
            reserved: 0,
        }
    }
}

impl ObservationHeader {
    /// A header for `state` (at most [`STATE_CAPACITY`] values; rad, grippers in [0, 1])
    /// and images of `spec`'s shape (`spec.state_dim` is not used); `episode_id` and
    /// `flags` start at 0.
    pub fn new(
        seq: u64,
        stamp_ns: u64,
        state: &[f32],
        spec: &ObservationSpec,
    ) -> Result<Self, Reason> {
        if state.len() > STATE_CAPACITY {
            return Err(Reason::StateDimOverCapacity);
        }
        let mut h = Self {
            seq,
            stamp_ns,
            state_dim: state.len() as u32,
            n_cams: spec.n_cams,
            height: spec.height,
            width: spec.width,
            ..Self::default()
        };
        h.state[..state.len()].copy_from_slice(state);
        Ok(h)
    }

    /// The valid state values (at most [`STATE_CAPACITY`], whatever `state_dim` says).
    pub fn state(&self) -> &[f32] {
        let n = (self.state_dim as usize).min(STATE_CAPACITY);
        &self.state[..n]
    }

    /// Whether `FLAG_IS_FIRST` is set.
    pub fn is_first(&self) -> bool {
        self.flags & FLAG_IS_FIRST != 0
    }

    /// Whether `FLAG_CONTEXT_ONLY` is set.
    pub fn context_only(&self) -> bool {
        self.flags & FLAG_CONTEXT_ONLY != 0
    }

    /// Expected payload bytes, `n_cams × height × width × 3`, without overflow.
    pub fn expected_payload_len(&self) -> Option<usize> {
        (self.n_cams as usize)
            .checked_mul(self.height as usize)?
            .checked_mul(self.width as usize)?
            .checked_mul(3)
    }

    /// Checks the header and the payload length against its own bounds and `spec`.
    /// Order: flags, state_dim bound, state_dim against spec, finite state, image bounds,
    /// image shape against spec, payload length.
    pub fn validate(&self, payload_len: usize, spec: &ObservationSpec) -> Result<(), Reason> {
        if self.flags & !FLAGS_KNOWN != 0 {
            return Err(Reason::UnknownFlags);
        }
        if self.state_dim as usize > STATE_CAPACITY {
            return Err(Reason::StateDimOverCapacity);
        }
        if self.state_dim != spec.state_dim {
            return Err(Reason::StateDimMismatch);
        }
        if !self.context_only() && self.state().iter().any(|v| !v.is_finite()) {
            return Err(Reason::NonFiniteState);
        }
        let side = 1..=MAX_IMAGE_SIDE;
        if !(1..=MAX_CAMERAS).contains(&self.n_cams)
            || !side.contains(&self.height)
            || !side.contains(&self.width)
        {
            return Err(Reason::ImageShapeOutOfBounds);
        }
        if (self.n_cams, self.height, self.width) != (spec.n_cams, spec.height, spec.width) {
            return Err(Reason::ImageShapeMismatch);
        }
        if self.expected_payload_len() != Some(payload_len) {
            return Err(Reason::PayloadLengthMismatch);
        }
        Ok(())
    }

    /// Whether the observation is older than `max_age_ns` on `clock` (a stamp in the
    /// future counts as fresh).
    pub fn is_stale(&self, clock: &dyn Clock, max_age_ns: u64) -> bool {
        clock.now_ns().saturating_sub(self.stamp_ns) > max_age_ns
    }
}

/// `ActionHeader::status`: the chunk is the policy's action.
pub const STATUS_OK: u32 = 0;
/// `ActionHeader::status`: hold the current position; `reason` says why. The payload
/// then holds the hold targets (the last applied command) or is empty.
pub const STATUS_HOLD: u32 = 1;

/// User header of `robottt/<robot>/action`; the payload is `[f32]`, the chunk of
/// `horizon × action_dim` absolute joint targets (rad, grippers in [0, 1]), row-major.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("robottt::ActionHeader")
)]
#[repr(C)]
pub struct ActionHeader {
    /// Sequence number of the daemon's actions.
    pub seq: u64,
    /// `seq` of the observation this answers.
    pub observation_seq: u64,
    /// Observation received → action published, ns.
    pub latency_ns: u64,
    /// `STATUS_OK` or `STATUS_HOLD`.
    pub status: u32,
    /// A [`Reason`] code (0 with `STATUS_OK`).
    pub reason: u32,
    /// Chunk length H, steps.
    pub horizon: u32,
    /// Action dimension A.
    pub action_dim: u32,
}

impl ActionHeader {
    /// Checks the header and the payload length (in f32 elements).
    pub fn validate(&self, payload_len: usize) -> Result<(), Reason> {
        if self.status != STATUS_OK && self.status != STATUS_HOLD {
            return Err(Reason::UnknownStatus);
        }
        if Reason::from_code(self.reason).is_none() {
            return Err(Reason::UnknownStatus);
        }
        if self.horizon > MAX_HORIZON || self.action_dim > MAX_ACTION_DIM {
            return Err(Reason::ActionShapeInvalid);
        }
        let n = self.horizon as usize * self.action_dim as usize;
        let ok = payload_len == n || (self.status == STATUS_HOLD && payload_len == 0);
        if !ok || (self.status == STATUS_OK && n == 0) {
            return Err(Reason::ActionShapeInvalid);
        }
        Ok(())
    }

    /// The hold reason, if this is a hold.
    pub fn hold_reason(&self) -> Option<Reason> {
        (self.status == STATUS_HOLD)
            .then(|| Reason::from_code(self.reason).unwrap_or(Reason::UnknownStatus))
    }
}

/// Control commands on `robottt/<robot>/control`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Command {
    /// Reset the policy state (a new episode).
    Reset = 1,
    /// Load context from the MCAP episode log at `path` (advance the state through it).
    LoadContext = 2,
    /// Snapshot the fast-weight state to `path`.
    Snapshot = 3,
    /// Restore the fast-weight state from `path`.
    Restore = 4,
    /// Report statistics.
    Stats = 5,
}

impl Command {
    /// The command of a wire code.
    pub fn from_code(code: u32) -> Option<Command> {
        [
            Command::Reset,
            Command::LoadContext,
            Command::Snapshot,
            Command::Restore,
            Command::Stats,
        ]
        .into_iter()
        .find(|c| *c as u32 == code)
    }
}

fn text_field(s: &str) -> Option<([u8; TEXT_CAPACITY], u32)> {
    let b = s.as_bytes();
    if b.len() > TEXT_CAPACITY {
        return None;
    }
    let mut out = [0u8; TEXT_CAPACITY];
    out[..b.len()].copy_from_slice(b);
    Some((out, b.len() as u32))
}

fn read_text(buf: &[u8; TEXT_CAPACITY], len: u32) -> Option<&str> {
    let b = buf.get(..len as usize)?;
    std::str::from_utf8(b).ok()
}

/// A request on `robottt/<robot>/control`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("robottt::ControlRequest")
)]
#[repr(C)]
pub struct ControlRequest {
    /// A [`Command`] code.
    pub command: u32,
    /// Valid bytes of `path`.
    pub path_len: u32,
    /// UTF-8 file path for `LoadContext`, `Snapshot`, `Restore`.
    pub path: [u8; TEXT_CAPACITY],
    /// [`CONTROL_FLAG_SEED`] or 0; other bits are refused.
    pub flags: u32,
    /// Padding; write 0.
    pub reserved: u32,
    /// The episode's noise seed for `Reset`, read only with [`CONTROL_FLAG_SEED`].
    pub seed: u64,
}

impl Default for ControlRequest {
    fn default() -> Self {
        Self {
            command: 0,
            path_len: 0,
            path: [0; TEXT_CAPACITY],
            flags: 0,
            reserved: 0,
            seed: 0,
        }
    }
}

impl ControlRequest {
    /// A request; `None` if `path` is longer than [`TEXT_CAPACITY`] bytes.
    pub fn new(command: Command, path: &str) -> Option<Self> {
        let (path, path_len) = text_field(path)?;
        Some(Self {
            command: command as u32,
            path_len,
            path,
            ..Self::default()
        })
    }

    /// A `Reset` whose episode draws its noise from `seed` (`None`: the daemon's `--seed`).
    pub fn reset(seed: Option<u64>) -> Self {
        Self {
            command: Command::Reset as u32,
            flags: if seed.is_some() { CONTROL_FLAG_SEED } else { 0 },
            seed: seed.unwrap_or(0),
            ..Self::default()
        }
    }

    /// The command, or `None` for an unknown code.
    pub fn command(&self) -> Option<Command> {
        Command::from_code(self.command)
    }

    /// The path, or `None` if `path_len` is over the capacity or the bytes are not UTF-8.
    pub fn path(&self) -> Option<&str> {
        read_text(&self.path, self.path_len)
    }

    /// The seed, if [`CONTROL_FLAG_SEED`] is set; `Err` with the unknown bits if `flags`
    /// has any.
    pub fn seed(&self) -> Result<Option<u64>, u32> {
        let unknown = self.flags & !CONTROL_FLAGS_KNOWN;
        if unknown != 0 {
            return Err(unknown);
        }
        Ok((self.flags & CONTROL_FLAG_SEED != 0).then_some(self.seed))
    }
}

/// The answer to a [`ControlRequest`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("robottt::ControlResponse")
)]
#[repr(C)]
pub struct ControlResponse {
    /// The request's command code.
    pub command: u32,
    /// 0 on success, else an error (see `message`).
    pub status: u32,
    /// Steps in the policy's context (after the command).
    pub context_len: u64,
    /// Observations served since start.
    pub steps: u64,
    /// Hold actions sent since start.
    pub holds: u64,
    /// Latency of the last step, ns.
    pub last_latency_ns: u64,
    /// Largest latency since start, ns.
    pub max_latency_ns: u64,
    /// Valid bytes of `message`.
    pub message_len: u32,
    /// Padding; write 0.
    pub reserved: u32,
    /// UTF-8 message (an error, or a note), truncated to [`TEXT_CAPACITY`] bytes.
    pub message: [u8; TEXT_CAPACITY],
}

impl Default for ControlResponse {
    fn default() -> Self {
        Self {
            command: 0,
            status: 0,
            context_len: 0,
            steps: 0,
            holds: 0,
            last_latency_ns: 0,
            max_latency_ns: 0,
            message_len: 0,
            reserved: 0,
            message: [0; TEXT_CAPACITY],
        }
    }
}

impl ControlResponse {
    /// Sets `message`, cut at a UTF-8 boundary to fit [`TEXT_CAPACITY`].
    pub fn set_message(&mut self, msg: &str) {
        let mut end = msg.len().min(TEXT_CAPACITY);
        while !msg.is_char_boundary(end) {
            end -= 1;
        }
        self.message = [0; TEXT_CAPACITY];
        self.message[..end].copy_from_slice(&msg.as_bytes()[..end]);
        self.message_len = end as u32;
    }

    /// The message, or `None` if `message_len` is over the capacity or not UTF-8.
    pub fn message(&self) -> Option<&str> {
        read_text(&self.message, self.message_len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;

    fn spec() -> ObservationSpec {
        ObservationSpec {
            state_dim: 14,
            n_cams: 3,
            height: 64,
            width: 64,
        }
    }

    fn obs() -> ObservationHeader {
        let state: Vec<f32> = (0..14).map(|i| i as f32 * 0.1).collect();
        let mut h = ObservationHeader::new(7, 1_000, &state, &spec()).unwrap();
        h.episode_id = 3;
        h.flags = FLAG_IS_FIRST;
        h
    }

    #[test]
    fn layouts_are_fixed() {
        assert_eq!(
            std::mem::size_of::<ObservationHeader>(),
            8 * 3 + 4 * 2 + 4 * STATE_CAPACITY + 4 * 4
        );
        assert_eq!(std::mem::align_of::<ObservationHeader>(), 8);
        assert_eq!(std::mem::size_of::<ActionHeader>(), 40);
        assert_eq!(
            std::mem::size_of::<ControlRequest>(),
            8 + TEXT_CAPACITY + 4 + 4 + 8
        );
        assert_eq!(std::mem::align_of::<ControlRequest>(), 8);
        assert_eq!(
            std::mem::offset_of!(ControlRequest, flags),
            8 + TEXT_CAPACITY
        );
        assert_eq!(
            std::mem::offset_of!(ControlRequest, seed),
            16 + TEXT_CAPACITY
        );
        assert_eq!(
            std::mem::size_of::<ControlResponse>(),
            8 + 5 * 8 + 8 + TEXT_CAPACITY
        );
        #[cfg(feature = "ipc")]
        {
            use iceoryx2::prelude::ZeroCopySend;
            assert_eq!(
                unsafe { <ObservationHeader as ZeroCopySend>::type_name() },
                "robottt::ObservationHeader"
            );
            assert_eq!(
                unsafe { <ActionHeader as ZeroCopySend>::type_name() },
                "robottt::ActionHeader"
            );
            assert_eq!(
                unsafe { <ControlRequest as ZeroCopySend>::type_name() },
                "robottt::ControlRequest"
            );
            assert_eq!(
                unsafe { <ControlResponse as ZeroCopySend>::type_name() },
                "robottt::ControlResponse"
            );
        }
    }

    #[test]
    fn observation_round_trips_through_bytes() {
        let h = obs();
        // What another process sees: the same bytes reinterpreted.
        let bytes: [u8; std::mem::size_of::<ObservationHeader>()] =
            unsafe { std::mem::transmute(h) };
        let back: ObservationHeader = unsafe { std::mem::transmute(bytes) };
        assert_eq!(back, h);
        assert_eq!(u64::from_le_bytes(bytes[0..8].try_into().unwrap()), 7);
        assert_eq!(back.state(), h.state());
        assert!(back.is_first() && !back.context_only());
        assert_eq!(back.validate(3 * 64 * 64 * 3, &spec()), Ok(()));
    }

    #[test]
    fn observation_validation_names_the_problem() {
        let len = spec().payload_len();
        let with = |f: &dyn Fn(&mut ObservationHeader)| {
            let mut h = obs();
            f(&mut h);
            h.validate(len, &spec())
        };
        assert_eq!(
            with(&|h| h.state_dim = 33),
            Err(Reason::StateDimOverCapacity)
        );
        assert_eq!(with(&|h| h.state_dim = 13), Err(Reason::StateDimMismatch));
        assert_eq!(
            with(&|h| h.state[2] = f32::NAN),
            Err(Reason::NonFiniteState)
        );
        assert_eq!(with(&|h| h.flags = 0x80), Err(Reason::UnknownFlags));
        assert_eq!(with(&|h| h.n_cams = 0), Err(Reason::ImageShapeOutOfBounds));
        assert_eq!(
            with(&|h| h.width = u32::MAX),
            Err(Reason::ImageShapeOutOfBounds)
        );
        assert_eq!(with(&|h| h.n_cams = 2), Err(Reason::ImageShapeMismatch));
        assert_eq!(
            obs().validate(len - 1, &spec()),
            Err(Reason::PayloadLengthMismatch)
        );
        // state_dim over capacity never reads past the array.
        let mut h = obs();
        h.state_dim = u32::MAX;
        assert_eq!(h.state().len(), STATE_CAPACITY);
        assert!(ObservationHeader::new(0, 0, &[0.0; 33], &spec()).is_err());
    }

    #[test]
    fn staleness_uses_the_given_clock() {
        let clock = ManualClock::new(1_000);
        let h = obs(); // stamp 1000 ns
        assert!(!h.is_stale(&clock, 50));
        clock.advance(50);
        assert!(!h.is_stale(&clock, 50));
        clock.advance(1);
        assert!(h.is_stale(&clock, 50));
        clock.set(0);
        assert!(
            !h.is_stale(&clock, 50),
            "a stamp ahead of the clock is fresh"
        );
    }

    #[test]
    fn action_header_validation() {
        let ok = ActionHeader {
            seq: 1,
            observation_seq: 7,
            latency_ns: 9,
            status: STATUS_OK,
            reason: 0,
            horizon: 16,
            action_dim: 14,
        };
        assert_eq!(ok.validate(16 * 14), Ok(()));
        assert_eq!(ok.validate(16 * 14 - 1), Err(Reason::ActionShapeInvalid));
        assert_eq!(ok.hold_reason(), None);
        let hold = ActionHeader {
            status: STATUS_HOLD,
            reason: Reason::Stale.code(),
            ..ok
        };
        assert_eq!(hold.validate(0), Ok(()));
        assert_eq!(hold.hold_reason(), Some(Reason::Stale));
        assert_eq!(
            ActionHeader { status: 7, ..ok }.validate(224),
            Err(Reason::UnknownStatus)
        );
        assert_eq!(
            ActionHeader { reason: 999, ..ok }.validate(224),
            Err(Reason::UnknownStatus)
        );
        assert_eq!(
            ActionHeader {
                horizon: 100_000,
                ..ok
            }
            .validate(224),
            Err(Reason::ActionShapeInvalid)
        );
        let n = Reason::ALL.len() as u32;
        assert_eq!(
            n, 15,
            "a new reason is added to the wire format and its tables"
        );
        for code in 0..n {
            assert_eq!(Reason::from_code(code).map(Reason::code), Some(code));
        }
        assert_eq!(Reason::from_code(n), None);
        let names: std::collections::HashSet<_> = Reason::ALL.iter().map(|r| r.name()).collect();
        assert_eq!(names.len(), Reason::ALL.len(), "reason names are distinct");
        for (i, r) in Reason::ALL.iter().enumerate() {
            assert_eq!(r.code() as usize, i, "ALL is in code order");
        }
    }

    #[test]
    fn control_messages_round_trip() {
        let r = ControlRequest::new(Command::LoadContext, "/data/ep 1 é.mcap").unwrap();
        let bytes: [u8; std::mem::size_of::<ControlRequest>()] = unsafe { std::mem::transmute(r) };
        let back: ControlRequest = unsafe { std::mem::transmute(bytes) };
        assert_eq!(back.command(), Some(Command::LoadContext));
        assert_eq!(back.path(), Some("/data/ep 1 é.mcap"));
        assert!(ControlRequest::new(Command::Snapshot, &"x".repeat(TEXT_CAPACITY + 1)).is_none());
        let mut bad = back;
        bad.path_len = 10_000;
        assert_eq!(bad.path(), None);
        bad.command = 99;
        assert_eq!(bad.command(), None);
        assert_eq!(back.seed(), Ok(None));

        // The seed, every bit of it, survives the bytes; without the flag it is not read.
        let r = ControlRequest::reset(Some(u64::MAX - 5));
        let bytes: [u8; std::mem::size_of::<ControlRequest>()] = unsafe { std::mem::transmute(r) };
        let back: ControlRequest = unsafe { std::mem::transmute(bytes) };
        assert_eq!(back.command(), Some(Command::Reset));
        assert_eq!(
            (back.flags, back.seed()),
            (CONTROL_FLAG_SEED, Ok(Some(u64::MAX - 5)))
        );
        assert_eq!(ControlRequest::reset(Some(0)).seed(), Ok(Some(0)));
        let mut unseeded = ControlRequest::reset(None);
        assert_eq!(unseeded.seed(), Ok(None));
        unseeded.seed = 42;
        assert_eq!(
            unseeded.seed(),
            Ok(None),
            "the seed is read only with its flag"
        );
        unseeded.flags = CONTROL_FLAG_SEED | 1 << 9;
        assert_eq!(unseeded.seed(), Err(1 << 9));

        let mut resp = ControlResponse {
            command: 5,
            steps: 10,
            holds: 2,
            ..ControlResponse::default()
        };
        resp.set_message(&"é".repeat(200)); // 400 bytes: cut at a char boundary
        assert_eq!(resp.message_len, 256);
        assert_eq!(resp.message().map(|m| m.chars().count()), Some(128));
        resp.message_len = 257;
        assert_eq!(resp.message(), None);
    }
}
