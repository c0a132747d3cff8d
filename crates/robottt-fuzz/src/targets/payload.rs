//! `observation` and `control`: the shared-memory payload checks (docs/wire-format.md).
//! The header bytes are what another process wrote; every bit pattern is a valid value
//! of these `#[repr(C)]` types, so a header is read field by field from the input.
//!
//! `observation`: `ObservationHeader::validate` against a micro policy's spec, and every
//! observation it accepts is served by the policy (step or context-only), as the daemon
//! does; a validated observation the policy refuses is a violation. `control`:
//! `ControlRequest` (command, path, seed), `ControlResponse::message` and
//! `ActionHeader::validate`, with their length promises checked.

use std::mem::{offset_of, size_of};

use robot_io::payload::{
    ActionHeader, ControlRequest, ControlResponse, FLAG_CONTEXT_ONLY, FLAG_IS_FIRST,
    ObservationHeader, ObservationSpec, Reason, STATE_CAPACITY, STATUS_HOLD, TEXT_CAPACITY,
};
use robottt::{Frame, MixerKind, Observation, Policy, TensorRef};

use crate::engine::{Outcome, Target};
use crate::error::Result;
use crate::micro;
use crate::mutate::{Field, Kind};

/// Header bytes of an observation.
const OBS: usize = size_of::<ObservationHeader>();

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// The header in `b` (zero-padded to its size: shared memory always holds a whole one).
fn observation_header(input: &[u8]) -> ObservationHeader {
    let mut b = [0u8; OBS];
    let n = input.len().min(OBS);
    b[..n].copy_from_slice(&input[..n]);
    let mut state = [0.0f32; STATE_CAPACITY];
    let s0 = offset_of!(ObservationHeader, state);
    for (i, v) in state.iter_mut().enumerate() {
        *v = f32::from_bits(u32_at(&b, s0 + 4 * i));
    }
    ObservationHeader {
        seq: u64_at(&b, offset_of!(ObservationHeader, seq)),
        stamp_ns: u64_at(&b, offset_of!(ObservationHeader, stamp_ns)),
        episode_id: u64_at(&b, offset_of!(ObservationHeader, episode_id)),
        flags: u32_at(&b, offset_of!(ObservationHeader, flags)),
        state_dim: u32_at(&b, offset_of!(ObservationHeader, state_dim)),
        state,
        n_cams: u32_at(&b, offset_of!(ObservationHeader, n_cams)),
        height: u32_at(&b, offset_of!(ObservationHeader, height)),
        width: u32_at(&b, offset_of!(ObservationHeader, width)),
        reserved: u32_at(&b, offset_of!(ObservationHeader, reserved)),
    }
}

/// The bytes of `h` as another process lays them out.
fn observation_bytes(h: &ObservationHeader) -> Vec<u8> {
    let mut b = vec![0u8; OBS];
    let mut put = |at: usize, v: &[u8]| b[at..at + v.len()].copy_from_slice(v);
    put(offset_of!(ObservationHeader, seq), &h.seq.to_le_bytes());
    put(
        offset_of!(ObservationHeader, stamp_ns),
        &h.stamp_ns.to_le_bytes(),
    );
    put(
        offset_of!(ObservationHeader, episode_id),
        &h.episode_id.to_le_bytes(),
    );
    put(offset_of!(ObservationHeader, flags), &h.flags.to_le_bytes());
    put(
        offset_of!(ObservationHeader, state_dim),
        &h.state_dim.to_le_bytes(),
    );
    for (i, v) in h.state.iter().enumerate() {
        put(
            offset_of!(ObservationHeader, state) + 4 * i,
            &v.to_le_bytes(),
        );
    }
    put(
        offset_of!(ObservationHeader, n_cams),
        &h.n_cams.to_le_bytes(),
    );
    put(
        offset_of!(ObservationHeader, height),
        &h.height.to_le_bytes(),
    );
    put(offset_of!(ObservationHeader, width), &h.width.to_le_bytes());
    put(
        offset_of!(ObservationHeader, reserved),
        &h.reserved.to_le_bytes(),
    );
    b
}

/// The observation target: one micro policy and its spec.
#[derive(Debug)]
pub struct ObservationTarget {
    policy: Policy,
    spec: ObservationSpec,
}

impl ObservationTarget {
    /// The target.
    pub fn new() -> Result<Self> {
        let cfg = micro::config(MixerKind::TttLinear, 0);
        let spec = ObservationSpec {
            state_dim: cfg.state_dim as u32,
            n_cams: cfg.n_cams as u32,
            height: cfg.image_size as u32,
            width: cfg.image_size as u32,
        };
        Ok(Self {
            policy: micro::policy(&cfg, 3)?,
            spec,
        })
    }

    /// Serves a validated observation as the daemon does.
    fn serve(&mut self, h: &ObservationHeader, payload: &[u8]) -> robottt::Result<()> {
        let c = self.policy.config();
        let shape = [c.n_cams, c.image_size, c.image_size, 3];
        let images = TensorRef::new(payload, &shape);
        if h.context_only() {
            return self.policy.observe_context(&Frame {
                images,
                instruction: "go",
                is_first: h.is_first(),
            });
        }
        self.policy.step(&Observation {
            images,
            state: TensorRef::vector(h.state()),
            instruction: "go",
            is_first: h.is_first(),
            noise: None,
        })?;
        Ok(())
    }
}

fn reason_depth(r: Reason) -> &'static str {
    match r {
        Reason::UnknownFlags => "1 flags refused",
        Reason::StateDimOverCapacity => "2 state_dim over capacity",
        Reason::StateDimMismatch => "3 state_dim mismatch",
        Reason::NonFiniteState => "4 non-finite state",
        Reason::ImageShapeOutOfBounds => "5 image shape out of bounds",
        Reason::ImageShapeMismatch => "6 image shape mismatch",
        Reason::PayloadLengthMismatch => "7 payload length mismatch",
        _ => "0 unexpected reason",
    }
}

impl Target for ObservationTarget {
    fn name(&self) -> &'static str {
        "observation"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        let (images, state) = micro::observation_data(self.policy.config(), 1);
        let mut seeds = Vec::new();
        for (flags, nan) in [
            (FLAG_IS_FIRST, false),
            (0, false),
            (FLAG_CONTEXT_ONLY, true),
        ] {
            let mut h = ObservationHeader::new(1, 2, &state, &self.spec)
                .map_err(|r| crate::error::Error::seed("observation", r))?;
            h.flags = flags;
            if nan {
                h.state[0] = f32::NAN;
            }
            let mut b = observation_bytes(&h);
            b.extend_from_slice(&images);
            seeds.push(b);
        }
        Ok(seeds)
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        let int = |at: usize, n: usize| Field::new(at, n, Kind::Int);
        let mut f = vec![
            int(offset_of!(ObservationHeader, seq), 8),
            int(offset_of!(ObservationHeader, stamp_ns), 8),
            int(offset_of!(ObservationHeader, episode_id), 8),
            int(offset_of!(ObservationHeader, flags), 4),
            int(offset_of!(ObservationHeader, state_dim), 4),
            Field::new(
                offset_of!(ObservationHeader, state),
                4 * STATE_CAPACITY,
                Kind::Floats,
            ),
            int(offset_of!(ObservationHeader, n_cams), 4),
            int(offset_of!(ObservationHeader, height), 4),
            int(offset_of!(ObservationHeader, width), 4),
            int(offset_of!(ObservationHeader, reserved), 4),
        ];
        if input.len() > OBS {
            f.push(Field::new(OBS, input.len() - OBS, Kind::Bytes));
        }
        f
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        let h = observation_header(input);
        let payload = input.get(OBS..).unwrap_or(&[]);
        match h.validate(payload.len(), &self.spec) {
            Err(r) => {
                let o = Outcome::at(reason_depth(r), "");
                if reason_depth(r).starts_with('0') {
                    o.violated(format!("validate gave {r}"))
                } else {
                    o
                }
            }
            Ok(()) => match self.serve(&h, payload) {
                Ok(()) => Outcome::at(
                    "9 served",
                    if h.context_only() { "context" } else { "step" },
                ),
                Err(e) => Outcome::at("8 valid", e.to_string()).violated(format!(
                    "a validated observation was refused by the policy: {e}"
                )),
            },
        }
    }
}

/// The control and action payload target. Input: a tag byte (request, response,
/// action), then the struct's bytes (zero-padded), then for an action its f32 payload.
#[derive(Debug, Default, Clone, Copy)]
pub struct Control;

const REQ: usize = size_of::<ControlRequest>();
const RESP: usize = size_of::<ControlResponse>();
const ACT: usize = size_of::<ActionHeader>();

fn padded<const N: usize>(b: &[u8]) -> [u8; N] {
    let mut a = [0u8; N];
    let n = b.len().min(N);
    a[..n].copy_from_slice(&b[..n]);
    a
}

fn request(b: &[u8]) -> ControlRequest {
    let b: [u8; REQ] = padded(b);
    let mut path = [0u8; TEXT_CAPACITY];
    let p0 = offset_of!(ControlRequest, path);
    path.copy_from_slice(&b[p0..p0 + TEXT_CAPACITY]);
    ControlRequest {
        command: u32_at(&b, offset_of!(ControlRequest, command)),
        path_len: u32_at(&b, offset_of!(ControlRequest, path_len)),
        path,
        flags: u32_at(&b, offset_of!(ControlRequest, flags)),
        reserved: u32_at(&b, offset_of!(ControlRequest, reserved)),
        seed: u64_at(&b, offset_of!(ControlRequest, seed)),
    }
}

fn response(b: &[u8]) -> ControlResponse {
    let b: [u8; RESP] = padded(b);
    let mut message = [0u8; TEXT_CAPACITY];
    let m0 = offset_of!(ControlResponse, message);
    message.copy_from_slice(&b[m0..m0 + TEXT_CAPACITY]);
    ControlResponse {
        command: u32_at(&b, offset_of!(ControlResponse, command)),
        status: u32_at(&b, offset_of!(ControlResponse, status)),
        context_len: u64_at(&b, offset_of!(ControlResponse, context_len)),
        steps: u64_at(&b, offset_of!(ControlResponse, steps)),
        holds: u64_at(&b, offset_of!(ControlResponse, holds)),
        last_latency_ns: u64_at(&b, offset_of!(ControlResponse, last_latency_ns)),
        max_latency_ns: u64_at(&b, offset_of!(ControlResponse, max_latency_ns)),
        message_len: u32_at(&b, offset_of!(ControlResponse, message_len)),
        reserved: u32_at(&b, offset_of!(ControlResponse, reserved)),
        message,
    }
}

fn action(b: &[u8]) -> ActionHeader {
    let b: [u8; ACT] = padded(b);
    ActionHeader {
        seq: u64_at(&b, offset_of!(ActionHeader, seq)),
        observation_seq: u64_at(&b, offset_of!(ActionHeader, observation_seq)),
        latency_ns: u64_at(&b, offset_of!(ActionHeader, latency_ns)),
        status: u32_at(&b, offset_of!(ActionHeader, status)),
        reason: u32_at(&b, offset_of!(ActionHeader, reason)),
        horizon: u32_at(&b, offset_of!(ActionHeader, horizon)),
        action_dim: u32_at(&b, offset_of!(ActionHeader, action_dim)),
    }
}

fn run_request(r: &ControlRequest) -> Outcome {
    let Some(cmd) = r.command() else {
        return Outcome::at("req 1 unknown command", "");
    };
    let path = r.path();
    if let Some(p) = path
        && (p.len() != r.path_len as usize || p.len() > TEXT_CAPACITY)
    {
        return Outcome::at("req 2 path", "").violated("path() does not have path_len bytes");
    }
    match (path, r.seed()) {
        (None, _) => Outcome::at("req 2 path refused", format!("{cmd:?}")),
        (_, Err(_)) => Outcome::at("req 3 flags refused", format!("{cmd:?}")),
        (Some(_), Ok(_)) => Outcome::at("req 4 accepted", format!("{cmd:?}")),
    }
}

fn run_action(h: &ActionHeader, payload_len: usize) -> Outcome {
    match h.validate(payload_len) {
        Err(r) => Outcome::at("act 1 refused", r.name()),
        Ok(()) => {
            let n = h.horizon as usize * h.action_dim as usize;
            let hold = h.status == STATUS_HOLD;
            let o = Outcome::at("act 2 accepted", if hold { "hold" } else { "ok" });
            if payload_len != n && !(hold && payload_len == 0) {
                o.violated("an accepted action's payload is not horizon x action_dim")
            } else if hold != h.hold_reason().is_some() {
                o.violated("hold_reason disagrees with the status")
            } else {
                o
            }
        }
    }
}

impl Target for Control {
    fn name(&self) -> &'static str {
        "control"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        let mut v = Vec::new();
        for r in [
            ControlRequest::new(robot_io::payload::Command::LoadContext, "/data/ep 1 é.mcap"),
            Some(ControlRequest::reset(Some(42))),
        ]
        .into_iter()
        .flatten()
        {
            let mut b = vec![0u8];
            let mut body = vec![0u8; REQ];
            body[..4].copy_from_slice(&r.command.to_le_bytes());
            body[4..8].copy_from_slice(&r.path_len.to_le_bytes());
            let p0 = offset_of!(ControlRequest, path);
            body[p0..p0 + TEXT_CAPACITY].copy_from_slice(&r.path);
            let f0 = offset_of!(ControlRequest, flags);
            body[f0..f0 + 4].copy_from_slice(&r.flags.to_le_bytes());
            let s0 = offset_of!(ControlRequest, seed);
            body[s0..s0 + 8].copy_from_slice(&r.seed.to_le_bytes());
            b.extend_from_slice(&body);
            v.push(b);
        }
        let mut resp = vec![1u8];
        let mut body = vec![0u8; RESP];
        let msg = "restored 3 steps — ok";
        let l0 = offset_of!(ControlResponse, message_len);
        body[l0..l0 + 4].copy_from_slice(&(msg.len() as u32).to_le_bytes());
        let m0 = offset_of!(ControlResponse, message);
        body[m0..m0 + msg.len()].copy_from_slice(msg.as_bytes());
        resp.extend_from_slice(&body);
        v.push(resp);
        let mut act = vec![2u8];
        let mut body = vec![0u8; ACT];
        body[offset_of!(ActionHeader, horizon)] = 2;
        body[offset_of!(ActionHeader, action_dim)] = 3;
        act.extend_from_slice(&body);
        act.extend((0..6).flat_map(|i| (i as f32).to_le_bytes()));
        v.push(act);
        Ok(v)
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        let int = |at: usize, n: usize| Field::new(1 + at, n, Kind::Int);
        let mut f = vec![Field::new(0, 1, Kind::Int)];
        match input.first().map(|t| t % 3) {
            Some(0) => f.extend([
                int(offset_of!(ControlRequest, command), 4),
                int(offset_of!(ControlRequest, path_len), 4),
                Field::new(
                    1 + offset_of!(ControlRequest, path),
                    TEXT_CAPACITY,
                    Kind::Text,
                ),
                int(offset_of!(ControlRequest, flags), 4),
                int(offset_of!(ControlRequest, seed), 8),
            ]),
            Some(1) => f.extend([
                int(offset_of!(ControlResponse, command), 4),
                int(offset_of!(ControlResponse, message_len), 4),
                Field::new(
                    1 + offset_of!(ControlResponse, message),
                    TEXT_CAPACITY,
                    Kind::Text,
                ),
            ]),
            _ => {
                f.extend([
                    int(offset_of!(ActionHeader, status), 4),
                    int(offset_of!(ActionHeader, reason), 4),
                    int(offset_of!(ActionHeader, horizon), 4),
                    int(offset_of!(ActionHeader, action_dim), 4),
                ]);
                if input.len() > 1 + ACT {
                    f.push(Field::new(1 + ACT, input.len() - 1 - ACT, Kind::Floats));
                }
            }
        }
        f
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        let Some((&tag, body)) = input.split_first() else {
            return Outcome::at("0 empty", "");
        };
        match tag % 3 {
            0 => run_request(&request(body)),
            1 => {
                let r = response(body);
                match r.message() {
                    None => Outcome::at("resp 1 message refused", ""),
                    Some(m) if m.len() != r.message_len as usize => Outcome::at("resp 2", "")
                        .violated("message() does not have message_len bytes"),
                    Some(_) => Outcome::at("resp 2 accepted", ""),
                }
            }
            _ => {
                let payload = body.len().saturating_sub(ACT) / 4;
                run_action(&action(body), payload)
            }
        }
    }
}
