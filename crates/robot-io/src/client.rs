//! A Rust client of `robottt-serve` (docs/serve.md), the counterpart of the Python
//! `robottt.client.RobotClient`: publishes an observation on `robottt/<robot>/observation`,
//! waits for the answer to *that* observation on `robottt/<robot>/action` (answers to
//! older ones are skipped), and sends control requests on `robottt/<robot>/control`.
//! Used by the daemon's tests and its transport bench; a robot written in Rust uses it
//! as is.

use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::prelude::ipc;

use crate::clock::{Clock, SystemMonotonic};
use crate::error::{Error, Result};
use crate::payload::{ActionHeader, Command, ControlRequest, ControlResponse, ObservationHeader};
use crate::service::{ActionReceiver, ControlClient, ObservationSender, ServiceNames, create_node};

/// The daemon's answer to one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// The action header as published (status, reason, the chunk's shape, stamps).
    pub header: ActionHeader,
    /// The chunk, row-major `[horizon, action_dim]` (empty for a hold without a chunk).
    pub chunk: Vec<f32>,
}

impl Answer {
    /// The answer's status (`STATUS_OK`, `STATUS_HOLD`, ...).
    pub fn status(&self) -> u32 {
        self.header.status
    }

    /// The answer's reason code (0 for OK).
    pub fn reason(&self) -> u32 {
        self.header.reason
    }
}

/// A client of one robot's three services. Fields drop in order: the ports before the
/// node they were made from.
pub struct RobotClient<C: Clock = SystemMonotonic> {
    obs: ObservationSender,
    act: ActionReceiver,
    ctl: ControlClient,
    _node: Node<ipc::Service>,
    clock: C,
    seq: u64,
    spin_ns: u64,
    timeout: Duration,
}

impl RobotClient<SystemMonotonic> {
    /// Opens (or creates) the services of `robot`, for observations of at most
    /// `max_payload` image bytes; `CLOCK_MONOTONIC` for the spin.
    pub fn connect(robot: &str, max_payload: usize) -> Result<Self> {
        Self::connect_with_clock(robot, max_payload, SystemMonotonic)
    }
}

impl<C: Clock> RobotClient<C> {
    /// [`RobotClient::connect`] with the spin's clock passed in.
    pub fn connect_with_clock(robot: &str, max_payload: usize, clock: C) -> Result<Self> {
        let node = create_node()?;
        let names = ServiceNames::new(robot);
        Ok(Self {
            obs: ObservationSender::open(&node, &names.observation, max_payload)?,
            act: ActionReceiver::open(&node, &names.action)?,
            ctl: ControlClient::open(&node, &names.control)?,
            _node: node,
            clock,
            // Sequence numbers increase within an episode across client restarts too.
            seq: 0,
            spin_ns: 0,
            timeout: Duration::from_secs(5),
        })
    }

    /// Busy-polls for an answer this long before sleeping on the event (0: sleep at once).
    pub fn with_spin_ns(mut self, spin_ns: u64) -> Self {
        self.spin_ns = spin_ns;
        self
    }

    /// Gives up on an answer after `timeout` (default 5 s).
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// Starts the sequence numbers after `seq` (a restarted client continuing an episode).
    pub fn with_first_seq(mut self, seq: u64) -> Self {
        self.seq = seq;
        self
    }

    /// The sequence number of the last observation sent.
    pub fn last_seq(&self) -> u64 {
        self.seq
    }

    /// Publishes `header` (its `seq` set here, the rest as given) with `images`, sent as
    /// is (no checks: tests send bad payloads on purpose), and waits for its answer.
    pub fn send(&mut self, mut header: ObservationHeader, images: &[u8]) -> Result<Answer> {
        self.seq += 1;
        header.seq = self.seq;
        self.obs.send(&header, images)?;
        let t0 = Instant::now();
        while t0.elapsed() < self.timeout {
            let wait = (self.timeout.saturating_sub(t0.elapsed())).min(Duration::from_millis(500));
            // `None` after a wake-up whose sample was already taken: wait again.
            let Some(s) = self.act.wait_spinning(&self.clock, self.spin_ns, wait)? else {
                continue;
            };
            let a = *s.user_header();
            if a.observation_seq != header.seq {
                continue;
            }
            a.validate(s.payload().len()).map_err(|reason| {
                Error::InvalidInput(format!("answer to observation {}: {reason:?}", header.seq))
            })?;
            return Ok(Answer {
                header: a,
                chunk: s.payload().to_vec(),
            });
        }
        Err(Error::Ipc(format!(
            "no answer to observation {} within {:?}",
            header.seq, self.timeout
        )))
    }

    /// Sends `command` with its path argument (empty for none) and waits for the response.
    pub fn control(&self, command: Command, path: &str) -> Result<ControlResponse> {
        let request = ControlRequest::new(command, path).ok_or_else(|| {
            Error::InvalidInput(format!("control path of {} bytes does not fit", path.len()))
        })?;
        self.request(&request)
    }

    /// Sends a prepared control request and waits for the response.
    pub fn request(&self, request: &ControlRequest) -> Result<ControlResponse> {
        self.ctl
            .request(request, self.timeout)?
            .ok_or_else(|| Error::Ipc(format!("no control response within {:?}", self.timeout)))
    }
}
