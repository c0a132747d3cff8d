//! Thin iceoryx2 wrappers for the daemon's services (docs/design.md §6): a publish-subscribe
//! service plus an event service of the same name, so a reader sleeps until the writer
//! notifies it (no busy polling). Service names: `robottt/<robot>/observation`,
//! `robottt/<robot>/action`, `robottt/<robot>/control`.
//!
//! A [`Receiver`]'s [`listener`](Receiver::listener) can be attached to a `WaitSet`
//! (with the control service and deadlines) or waited on directly with
//! [`Receiver::wait`]. The control service is request-response ([`ControlServer`],
//! [`ControlClient`]) with an event of the same name that clients and the server
//! notify after sending, so neither side polls.
//!
//! Spin, then block: on a VM a vCPU that halted in that sleep takes on the order of
//! 100 µs to wake (docs/serve.md "Measured"), more than the whole transport. A reader
//! that expects an answer soon can first poll for a bounded budget ([`spin_poll`],
//! [`Receiver::wait_spinning`]) and sleep on the event only when nothing came within it.
//! The poll keeps the calling core busy (yielding it to any other task that wants it)
//! for up to the budget per wait; a budget of 0 is the plain blocking wait.

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeCleanupFailure, NodeState};
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{CallbackProgression, ZeroCopySend, ipc};
use iceoryx2::sample::Sample;
use iceoryx2::service::service_name::ServiceName;

use crate::clock::Clock;
use crate::error::{Error, Result};
use crate::payload::{
    ActionHeader, ControlRequest, ControlResponse, ObservationHeader, ObservationSpec, Reason,
};

/// Samples a subscriber holds before the oldest is overwritten (iceoryx2's safe overflow),
/// on every publish-subscribe service of the robot: a client that sends faster than the
/// policy steps (a flood) loses nothing below this many waiting observations; the daemon
/// drains them all and steps the newest (docs/serve.md "Per observation"). The Python
/// client sets the same value (`robottt.client.SUBSCRIBER_BUFFER`).
pub const SUBSCRIBER_BUFFER: usize = 64;

fn ipc_err(what: &str, e: impl Debug) -> Error {
    Error::Ipc(format!("{what}: {e:?}"))
}

/// Polls `poll` in a tight loop (`sched_yield` between polls) until it yields
/// a value or an error, or until `budget_ns` have passed on `clock` since the call;
/// `Ok(None)` then. A budget of 0 returns `Ok(None)` at once without polling; any other
/// budget polls at least once, and once more after the budget is spent (so a value
/// that came at the last moment is not missed). Blocks nothing: the caller sleeps on
/// its event afterwards.
pub fn spin_poll<T, E>(
    clock: &impl Clock,
    budget_ns: u64,
    mut poll: impl FnMut() -> std::result::Result<Option<T>, E>,
) -> std::result::Result<Option<T>, E> {
    if budget_ns == 0 {
        return Ok(None);
    }
    let start = clock.now_ns();
    loop {
        let spent = clock.now_ns().saturating_sub(start) >= budget_ns;
        if let Some(v) = poll()? {
            return Ok(Some(v));
        }
        if spent {
            return Ok(None);
        }
        // Yield, not `spin_loop()`: the core stays awake either way (no halt, so no
        // wake-up), but on a loaded machine the scheduler puts the two peers on one
        // core, and a pure spin keeps the peer that must answer off it for the whole
        // budget (measured at load 8 on 2 vCPUs, daemon and client spinning 200 µs:
        // p50 18.6 µs yielding, 58 µs spinning 20 µs before yielding, 425 µs spinning).
        // `sched_yield` hands the core to whoever is waiting and returns at once if
        // nobody is.
        std::thread::yield_now();
    }
}

/// The three service names of a robot.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// `robottt/<robot>/observation`.
    pub observation: String,
    /// `robottt/<robot>/action`.
    pub action: String,
    /// `robottt/<robot>/control`.
    pub control: String,
}

impl ServiceNames {
    /// The names for `robot` (e.g. `yam-bimanual`).
    pub fn new(robot: &str) -> Self {
        Self {
            observation: format!("robottt/{robot}/observation"),
            action: format!("robottt/{robot}/action"),
            control: format!("robottt/{robot}/control"),
        }
    }
}

/// Removes the resources of dead nodes (processes that crashed) from iceoryx2's default
/// root folder; returns how many were cleaned. iceoryx2 0.10 API:
/// `Node::list` → `NodeState::Dead(view)` → `view.try_remove_stale_resources()`.
pub fn cleanup_stale_nodes() -> Result<usize> {
    let mut cleaned = 0;
    let mut failures = Vec::new();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                // Another process (a daemon starting beside this one) has it: not ours to fail on.
                Err(
                    NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode
                    | NodeCleanupFailure::ResourcesAlreadyCleanedUp,
                ) => {}
                Err(e) => failures.push(format!("{e:?}")),
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_err("listing iceoryx2 nodes", e))?;
    if !failures.is_empty() && cleaned == 0 {
        return Err(Error::Ipc(format!(
            "could not clean stale nodes: {}",
            failures.join(", ")
        )));
    }
    Ok(cleaned)
}

/// Cleans stale nodes, then creates a node.
pub fn create_node() -> Result<Node<ipc::Service>> {
    cleanup_stale_nodes()?;
    NodeBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("creating an iceoryx2 node", e))
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| ipc_err(&format!("service name {name:?}"), e))
}

/// The writing side of a service: a publisher of `[T]` with user header `H`, and a
/// notifier that wakes the readers after each sample.
pub struct Sender<H: Debug + ZeroCopySend + 'static, T: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<ipc::Service, [T], H>,
    notifier: Notifier<ipc::Service>,
    max_len: usize,
}

impl<H, T> Sender<H, T>
where
    H: Debug + ZeroCopySend + Copy + Default + 'static,
    T: Debug + ZeroCopySend + Copy + 'static,
{
    /// Opens (or creates) `name` for sending payloads of at most `max_len` elements.
    pub fn open(node: &Node<ipc::Service>, name: &str, max_len: usize) -> Result<Self> {
        let sn = service_name(name)?;
        let pubsub = node
            .service_builder(&sn)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .open_or_create()
            .map_err(|e| ipc_err(&format!("opening {name}"), e))?;
        let publisher = pubsub
            .publisher_builder()
            .initial_max_slice_len(max_len.max(1))
            .create()
            .map_err(|e| ipc_err(&format!("publisher on {name}"), e))?;
        let event = node
            .service_builder(&sn)
            .event()
            .open_or_create()
            .map_err(|e| ipc_err(&format!("opening event {name}"), e))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err(&format!("notifier on {name}"), e))?;
        Ok(Self {
            publisher,
            notifier,
            max_len: max_len.max(1),
        })
    }

    /// Sends one sample (zero-copy: the payload is written once, into shared memory) and
    /// wakes the readers. Returns the number of subscribers reached.
    pub fn send(&self, header: &H, payload: &[T]) -> Result<usize> {
        if payload.len() > self.max_len {
            return Err(Error::Limit {
                what: "payload length",
                value: payload.len() as u64,
                max: self.max_len as u64,
            });
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| ipc_err("loaning a sample", e))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(payload);
        let n = sample.send().map_err(|e| ipc_err("sending a sample", e))?;
        self.notifier
            .notify()
            .map_err(|e| ipc_err("notifying", e))?;
        Ok(n)
    }
}

/// The reading side of a service: a subscriber and the listener its sender notifies.
pub struct Receiver<H: Debug + ZeroCopySend + 'static, T: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<ipc::Service, [T], H>,
    listener: Listener<ipc::Service>,
}

impl<H, T> Receiver<H, T>
where
    H: Debug + ZeroCopySend + 'static,
    T: Debug + ZeroCopySend + 'static,
{
    /// Opens (or creates) `name` for receiving.
    pub fn open(node: &Node<ipc::Service>, name: &str) -> Result<Self> {
        let sn = service_name(name)?;
        let pubsub = node
            .service_builder(&sn)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .open_or_create()
            .map_err(|e| ipc_err(&format!("opening {name}"), e))?;
        let subscriber = pubsub
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| ipc_err(&format!("subscriber on {name}"), e))?;
        let event = node
            .service_builder(&sn)
            .event()
            .open_or_create()
            .map_err(|e| ipc_err(&format!("opening event {name}"), e))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| ipc_err(&format!("listener on {name}"), e))?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// The listener to attach to a `WaitSet` (`waitset.attach_notification(rx.listener())`).
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Whether a sample is waiting (does not block, takes nothing).
    pub fn has_samples(&self) -> Result<bool> {
        self.subscriber
            .has_samples()
            .map_err(|e| ipc_err("looking for samples", e))
    }

    /// The next sample if one is waiting (does not block).
    pub fn try_receive(&self) -> Result<Option<Sample<ipc::Service, [T], H>>> {
        self.subscriber
            .receive()
            .map_err(|e| ipc_err("receiving", e))
    }

    /// The next sample, sleeping on the event (not polling) up to `timeout` for one.
    /// `None` after the timeout, or after a wake whose sample another call already took.
    pub fn wait(&self, timeout: Duration) -> Result<Option<Sample<ipc::Service, [T], H>>> {
        if let Some(s) = self.try_receive()? {
            return Ok(Some(s));
        }
        // Notifications of samples already taken would end the sleep at once: drop them,
        // then look again, since a sample may have come in between.
        self.listener
            .try_wait(|_| {})
            .map_err(|e| ipc_err("draining events", e))?;
        if let Some(s) = self.try_receive()? {
            return Ok(Some(s));
        }
        self.listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| ipc_err("waiting for an event", e))?;
        self.try_receive()
    }

    /// [`wait`](Self::wait), after polling for a sample for up to `spin_ns` on `clock`
    /// ([`spin_poll`]): a sample that comes within the spin is taken without sleeping,
    /// so without a wake-up. Then sleeps up to `timeout` as `wait` does. Keeps the core
    /// busy for up to `spin_ns` when nothing comes; `spin_ns` 0 is exactly `wait`.
    pub fn wait_spinning(
        &self,
        clock: &impl Clock,
        spin_ns: u64,
        timeout: Duration,
    ) -> Result<Option<Sample<ipc::Service, [T], H>>> {
        if let Some(s) = spin_poll(clock, spin_ns, || self.try_receive())? {
            return Ok(Some(s));
        }
        self.wait(timeout)
    }
}

/// Sender of `robottt/<robot>/observation`.
pub type ObservationSender = Sender<ObservationHeader, u8>;
/// Receiver of `robottt/<robot>/observation`.
pub type ObservationReceiver = Receiver<ObservationHeader, u8>;
/// Sender of `robottt/<robot>/action`.
pub type ActionSender = Sender<ActionHeader, f32>;
/// Receiver of `robottt/<robot>/action`.
pub type ActionReceiver = Receiver<ActionHeader, f32>;

/// Checks a received observation against `spec`: the header and its payload length.
pub fn validate_observation(
    sample: &Sample<ipc::Service, [u8], ObservationHeader>,
    spec: &ObservationSpec,
) -> std::result::Result<(), Reason> {
    sample.user_header().validate(sample.payload().len(), spec)
}

fn open_event(
    node: &Node<ipc::Service>,
    sn: &ServiceName,
    name: &str,
) -> Result<(Notifier<ipc::Service>, Listener<ipc::Service>)> {
    let event = node
        .service_builder(sn)
        .event()
        .open_or_create()
        .map_err(|e| ipc_err(&format!("opening event {name}"), e))?;
    let notifier = event
        .notifier_builder()
        .create()
        .map_err(|e| ipc_err(&format!("notifier on {name}"), e))?;
    let listener = event
        .listener_builder()
        .create()
        .map_err(|e| ipc_err(&format!("listener on {name}"), e))?;
    Ok((notifier, listener))
}

/// The daemon's side of `robottt/<robot>/control`.
pub struct ControlServer {
    server: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
}

impl ControlServer {
    /// Opens (or creates) the control service `name`.
    pub fn open(node: &Node<ipc::Service>, name: &str) -> Result<Self> {
        let sn = service_name(name)?;
        let rr = node
            .service_builder(&sn)
            .request_response::<ControlRequest, ControlResponse>()
            .open_or_create()
            .map_err(|e| ipc_err(&format!("opening {name}"), e))?;
        let server = rr
            .server_builder()
            .create()
            .map_err(|e| ipc_err(&format!("server on {name}"), e))?;
        let (notifier, listener) = open_event(node, &sn, name)?;
        Ok(Self {
            server,
            notifier,
            listener,
        })
    }

    /// The listener clients notify, to attach to the daemon's `WaitSet`.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Whether a request is waiting (does not block, takes nothing).
    pub fn has_pending(&self) -> Result<bool> {
        self.server
            .has_requests()
            .map_err(|e| ipc_err("looking for requests", e))
    }

    /// Answers every waiting request with `handler`; returns how many were answered.
    pub fn serve_pending(
        &self,
        mut handler: impl FnMut(&ControlRequest) -> ControlResponse,
    ) -> Result<usize> {
        self.listener
            .try_wait(|_| {})
            .map_err(|e| ipc_err("draining events", e))?;
        let mut n = 0;
        while let Some(active) = self
            .server
            .receive()
            .map_err(|e| ipc_err("receiving a request", e))?
        {
            let response = handler(active.payload());
            active
                .send_copy(response)
                .map_err(|e| ipc_err("sending a response", e))?;
            n += 1;
        }
        if n > 0 {
            self.notifier
                .notify()
                .map_err(|e| ipc_err("notifying", e))?;
        }
        Ok(n)
    }
}

/// A client of `robottt/<robot>/control`.
pub struct ControlClient {
    client: Client<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    notifier: Notifier<ipc::Service>,
    listener: Listener<ipc::Service>,
}

impl ControlClient {
    /// Opens (or creates) the control service `name`.
    pub fn open(node: &Node<ipc::Service>, name: &str) -> Result<Self> {
        let sn = service_name(name)?;
        let rr = node
            .service_builder(&sn)
            .request_response::<ControlRequest, ControlResponse>()
            .open_or_create()
            .map_err(|e| ipc_err(&format!("opening {name}"), e))?;
        let client = rr
            .client_builder()
            .create()
            .map_err(|e| ipc_err(&format!("client on {name}"), e))?;
        let (notifier, listener) = open_event(node, &sn, name)?;
        Ok(Self {
            client,
            notifier,
            listener,
        })
    }

    /// Sends `request` and sleeps on the event for the response, at most about
    /// `timeout` in total (four waits of a quarter each, since other clients' traffic
    /// also wakes it). `None` if no response came.
    pub fn request(
        &self,
        request: &ControlRequest,
        timeout: Duration,
    ) -> Result<Option<ControlResponse>> {
        let pending = self
            .client
            .send_copy(*request)
            .map_err(|e| ipc_err("sending a request", e))?;
        self.notifier
            .notify()
            .map_err(|e| ipc_err("notifying", e))?;
        for _ in 0..4 {
            if let Some(r) = pending
                .receive()
                .map_err(|e| ipc_err("receiving a response", e))?
            {
                return Ok(Some(*r.payload()));
            }
            self.listener
                .timed_wait(|_| {}, timeout / 4)
                .map_err(|e| ipc_err("waiting for an event", e))?;
        }
        Ok(pending
            .receive()
            .map_err(|e| ipc_err("receiving a response", e))?
            .map(|r| *r.payload()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;
    use std::cell::Cell;

    #[test]
    fn spin_poll_returns_what_comes_within_the_budget() {
        let clock = ManualClock::new(1_000);
        let polls = Cell::new(0u32);
        // Each poll takes 1 µs; the value is there at the fifth.
        let got = spin_poll(&clock, 100_000, || {
            polls.set(polls.get() + 1);
            clock.advance(1_000);
            Ok::<_, ()>((polls.get() == 5).then_some(42))
        });
        assert_eq!(got, Ok(Some(42)));
        assert_eq!(polls.get(), 5);
        assert_eq!(clock.now_ns(), 6_000, "no poll after the value came");
    }

    #[test]
    fn spin_poll_gives_up_after_the_budget() {
        let clock = ManualClock::new(0);
        let polls = Cell::new(0u32);
        // 1 µs a poll, a 10 µs budget: polls at 0..=10 µs, then gives up.
        let got = spin_poll(&clock, 10_000, || {
            polls.set(polls.get() + 1);
            clock.advance(1_000);
            Ok::<Option<()>, ()>(None)
        });
        assert_eq!(got, Ok(None));
        assert_eq!(polls.get(), 11);
        // A clock that stands still never ends the spin by itself: a value ends it.
        let still = ManualClock::new(0);
        let n = Cell::new(0u32);
        let got = spin_poll(&still, 1, || {
            n.set(n.get() + 1);
            Ok::<_, ()>((n.get() == 1000).then_some(()))
        });
        assert_eq!((got, n.get()), (Ok(Some(())), 1000));
    }

    #[test]
    fn spin_poll_zero_budget_does_not_poll_and_errors_end_it() {
        let clock = ManualClock::new(0);
        let got = spin_poll(&clock, 0, || -> std::result::Result<Option<()>, ()> {
            panic!("polled with a zero budget")
        });
        assert_eq!(got, Ok(None));
        let polls = Cell::new(0u32);
        let got = spin_poll(&clock, 1_000_000, || {
            polls.set(polls.get() + 1);
            Err::<Option<()>, _>("gone")
        });
        assert_eq!((got, polls.get()), (Err("gone"), 1));
    }

    #[test]
    fn spin_poll_on_the_os_clock_ends_near_its_budget() {
        // A measured bound that cannot flake: at least the budget (the clock is
        // monotonic); the upper bound is generous for a preempted CI machine.
        let clock = crate::clock::MonotonicClock::new();
        let t0 = std::time::Instant::now();
        let got = spin_poll(&clock, 2_000_000, || Ok::<Option<()>, ()>(None));
        let took = t0.elapsed();
        assert_eq!(got, Ok(None));
        assert!(took >= Duration::from_millis(2), "{took:?}");
        assert!(took < Duration::from_secs(5), "{took:?}");
    }
}
