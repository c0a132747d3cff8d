//! The openpi endpoint's sockets (docs/robots.md "openpi clients"): one acceptor thread
//! and a thread per connection (the daemon is synchronous; the sockets block). The HTTP
//! request head is read here (httparse) and the upgrade answered here, so that
//! `GET /healthz` (200, no upgrade) and a refusal past `openpi_max_connections` (HTTP 503
//! with the reason) are answered before any websocket; the frames are [`super::ws`]'s.
//!
//! A connection: the upgrade, the metadata frame, then request/reply through its
//! [`Session`]. An observation that cannot be served gets a text frame with the reason
//! and close 1011, as openpi's server does; the next connection is served as usual.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use super::request::Session;
use super::ws::{Conn, Message, WsError};
use super::{CameraMap, OpenpiConfig};
use crate::daemon::Daemon;
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::logger::{LogTarget, Logger};
use crate::stats::fmt_ns;
use robot_io::clock::Clock;
use robot_io::guard::ActionGuard;

/// Where the endpoint's lines go (stderr in the binary); called from its threads.
pub type Report = Arc<dyn Fn(&str) + Send + Sync>;

/// Longest wait for a client's request head, or for its close frame after an error.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest a reply may wait for a client that does not read.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(10);
/// After an error without a close handshake: stop reading the client after this long
/// without a byte.
pub const DRAIN_IDLE: Duration = Duration::from_secs(1);
/// Largest HTTP request head, bytes.
pub const MAX_HEAD_BYTES: usize = 16 << 10;
/// Connections past `max_connections` still read (to answer 503 or /healthz); more than
/// that are closed unanswered.
pub const EXTRA_HANDSHAKES: usize = 8;
/// Longest error text frame, bytes.
pub const MAX_ERROR_TEXT: usize = 4096;

/// What a connection needs to open its session: the policy to copy, the guard, the log
/// target and the metadata frame.
pub struct Factory<C> {
    /// Never stepped: each connection starts from a copy of it (W0).
    pub template: Engine,
    /// The iceoryx2 path's guard (URDF limits, step limits).
    pub guard: ActionGuard,
    /// The daemon's clock.
    pub clock: C,
    /// openpi camera names → checkpoint cameras.
    pub map: Arc<CameraMap>,
    /// The run's log target (connection `n` logs to `<run>-openpi<nnnn>-ep<NNNNN>.mcap`)
    /// and the log queue capacity; `None`: no log.
    pub log: Option<(LogTarget, usize)>,
    /// The metadata frame, sent first on every connection.
    pub metadata: Vec<u8>,
    /// The instruction of an episode whose client sends no prompt.
    pub instruction: String,
}

impl<C: Clock + Clone> Factory<C> {
    /// The session of connection `id`: its own policy state, guard memory and log files.
    pub fn open(&self, id: u64) -> Result<Session<C>> {
        let engine = self.template.fork()?;
        let logger = match &self.log {
            Some((t, capacity)) => Some(Logger::start(
                LogTarget {
                    run: format!("{}-openpi{id:04}", t.run),
                    ..t.clone()
                },
                *capacity,
            )?),
            None => None,
        };
        let mut daemon = Daemon::new(engine, self.guard.clone(), self.clock.clone(), None, logger)?;
        // The client executes chunks open loop: its last command is not the last row 0.
        daemon.set_guard_from_state(true);
        Ok(Session::new(
            daemon,
            Arc::clone(&self.map),
            self.instruction.clone(),
        ))
    }
}

struct Shared<C> {
    factory: Factory<C>,
    max_connections: usize,
    max_message_bytes: usize,
    stop: AtomicBool,
    active: AtomicUsize,
    handshaking: AtomicUsize,
    /// Accepted sockets (for shutting them down at stop).
    next_socket: AtomicU64,
    /// Websocket sessions: connection `n` in the log names and the report lines.
    next_session: AtomicU64,
    streams: Mutex<Vec<(u64, TcpStream)>>,
    threads: Mutex<Vec<JoinHandle<()>>>,
    report: Report,
}

/// The running endpoint; [`Server::stop`] ends it.
pub struct Server<C: Clock + Clone + Send + Sync + 'static> {
    addr: SocketAddr,
    shared: Arc<Shared<C>>,
    acceptor: Option<JoinHandle<()>>,
}

impl<C: Clock + Clone + Send + Sync + 'static> Server<C> {
    /// Binds `cfg.listen` and starts accepting.
    pub fn start(cfg: &OpenpiConfig, factory: Factory<C>, report: Report) -> Result<Self> {
        let listener = TcpListener::bind(cfg.listen).map_err(|e| {
            Error::net("binding the listen address", format!("{}: {e}", cfg.listen))
        })?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::net("reading the bound address", e))?;
        let shared = Arc::new(Shared {
            factory,
            max_connections: cfg.max_connections,
            max_message_bytes: cfg.max_message_bytes,
            stop: AtomicBool::new(false),
            active: AtomicUsize::new(0),
            handshaking: AtomicUsize::new(0),
            next_socket: AtomicU64::new(0),
            next_session: AtomicU64::new(1),
            streams: Mutex::new(Vec::new()),
            threads: Mutex::new(Vec::new()),
            report,
        });
        let s = Arc::clone(&shared);
        let acceptor = std::thread::Builder::new()
            .name("robottt-openpi".into())
            .spawn(move || accept_loop(&s, &listener))
            .map_err(|e| Error::net("starting the acceptor thread", e))?;
        Ok(Self {
            addr,
            shared,
            acceptor: Some(acceptor),
        })
    }

    /// The bound address (the port chosen for `:0`).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting, closes every connection (each finishes its log) and joins the
    /// threads.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // Wake the acceptor out of accept() with a connection of our own.
        let mut wake = self.addr;
        if wake.ip().is_unspecified() {
            wake.set_ip(std::net::Ipv4Addr::LOCALHOST.into());
        }
        let _ = TcpStream::connect_timeout(&wake, Duration::from_secs(1));
        if let Some(a) = self.acceptor.take() {
            let _ = a.join();
        }
        if let Ok(streams) = self.shared.streams.lock() {
            for (_, s) in streams.iter() {
                let _ = s.shutdown(Shutdown::Both);
            }
        }
        let threads = self
            .shared
            .threads
            .lock()
            .map(|mut t| std::mem::take(&mut *t))
            .unwrap_or_default();
        for t in threads {
            let _ = t.join();
        }
    }
}

impl<C: Clock + Clone + Send + Sync + 'static> Drop for Server<C> {
    fn drop(&mut self) {
        if self.acceptor.is_some() {
            self.shutdown();
        }
    }
}

fn accept_loop<C: Clock + Clone + Send + Sync + 'static>(
    shared: &Arc<Shared<C>>,
    listener: &TcpListener,
) {
    for conn in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let stream = match conn {
            Ok(s) => s,
            Err(e) => {
                (shared.report)(&format!("openpi: accepting a connection: {e}"));
                // EMFILE and the like: do not spin on them.
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        if let Ok(mut t) = shared.threads.lock() {
            t.retain(|h| !h.is_finished());
        }
        let busy = shared.active.load(Ordering::SeqCst) + shared.handshaking.load(Ordering::SeqCst);
        if busy >= shared.max_connections + EXTRA_HANDSHAKES {
            // Too many at once even to answer: closed unread.
            continue;
        }
        shared.handshaking.fetch_add(1, Ordering::SeqCst);
        let s = Arc::clone(shared);
        let spawned = std::thread::Builder::new()
            .name("robottt-openpi-conn".into())
            .spawn(move || {
                // A bug (ours or a dependency's) ends this connection, not the daemon; the
                // slot and the log are released by unwinding.
                let run = std::panic::AssertUnwindSafe(|| connection(&s, stream));
                if std::panic::catch_unwind(run).is_err() {
                    (s.report)("openpi: a connection thread panicked; the daemon goes on");
                }
            });
        match spawned {
            Ok(h) => {
                if let Ok(mut t) = shared.threads.lock() {
                    t.push(h);
                }
            }
            Err(e) => {
                shared.handshaking.fetch_sub(1, Ordering::SeqCst);
                (shared.report)(&format!("openpi: cannot start a connection thread: {e}"));
            }
        }
    }
}

/// The fields of an HTTP request head the endpoint looks at.
#[derive(Debug, Default, PartialEq)]
pub struct Head {
    /// `GET`, ...
    pub method: String,
    /// The path without the query.
    pub path: String,
    /// `Upgrade: websocket` with `Connection: upgrade`.
    pub websocket: bool,
    /// `Sec-WebSocket-Key`.
    pub key: Option<String>,
    /// `Sec-WebSocket-Version`.
    pub version: Option<String>,
}

fn has_token(value: &[u8], token: &str) -> bool {
    String::from_utf8_lossy(value)
        .split(',')
        .any(|t| t.trim().eq_ignore_ascii_case(token))
}

/// Parses a complete request head: `Ok(Some((head, its length)))`, `Ok(None)` if more
/// bytes are needed, `Err` for one that is not HTTP.
pub fn parse_head(buf: &[u8]) -> Result<Option<(Head, usize)>, String> {
    let mut headers = [httparse::EMPTY_HEADER; 32];
    let mut req = httparse::Request::new(&mut headers);
    let len = match req.parse(buf) {
        Ok(httparse::Status::Complete(n)) => n,
        Ok(httparse::Status::Partial) => return Ok(None),
        Err(e) => return Err(format!("not an HTTP request: {e}")),
    };
    let mut head = Head {
        method: req.method.unwrap_or_default().to_owned(),
        path: req
            .path
            .unwrap_or_default()
            .split('?')
            .next()
            .unwrap_or_default()
            .to_owned(),
        ..Head::default()
    };
    let (mut upgrade, mut connection) = (false, false);
    for h in req.headers.iter() {
        let text = || String::from_utf8_lossy(h.value).trim().to_owned();
        match h.name.to_ascii_lowercase().as_str() {
            "upgrade" => upgrade = has_token(h.value, "websocket"),
            "connection" => connection = has_token(h.value, "upgrade"),
            "sec-websocket-key" => head.key = Some(text()),
            "sec-websocket-version" => head.version = Some(text()),
            _ => {}
        }
    }
    head.websocket = upgrade && connection;
    Ok(Some((head, len)))
}

fn respond(stream: &mut TcpStream, status: &str, body: &str) {
    let r = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(r.as_bytes());
    let _ = stream.flush();
}

/// Reads the request head; `Ok((head, bytes after it))`.
fn read_head(stream: &mut TcpStream) -> Result<(Head, Vec<u8>), String> {
    stream
        .set_read_timeout(Some(HANDSHAKE_TIMEOUT))
        .map_err(|e| e.to_string())?;
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = stream
            .read(&mut chunk)
            .map_err(|e| format!("reading the request: {e}"))?;
        if n == 0 {
            return Err("closed before a complete request".into());
        }
        buf.extend_from_slice(&chunk[..n]);
        if let Some((head, len)) = parse_head(&buf)? {
            return Ok((head, buf.split_off(len)));
        }
        if buf.len() > MAX_HEAD_BYTES {
            return Err(format!("request head over {MAX_HEAD_BYTES} bytes"));
        }
    }
}

/// CPU time of the calling thread, ns (`CLOCK_THREAD_CPUTIME_ID`): a request's own cost,
/// which a loaded machine's preemption does not inflate as it does the wall time.
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock exists on Linux (a failure
    // leaves ts at 0).
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    let secs = u64::try_from(ts.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(ts.tv_nsec).unwrap_or(0);
    secs.saturating_mul(1_000_000_000).saturating_add(nanos)
}

/// Frees a connection slot when the connection ends, however it ends.
struct Slot<'a>(&'a AtomicUsize);

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn claim(active: &AtomicUsize, max: usize) -> Option<Slot<'_>> {
    active
        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
            (n < max).then_some(n + 1)
        })
        .ok()
        .map(|_| Slot(active))
}

fn connection<C: Clock + Clone + Send + Sync + 'static>(shared: &Shared<C>, mut stream: TcpStream) {
    let id = shared.next_socket.fetch_add(1, Ordering::SeqCst);
    if let (Ok(mut v), Ok(s)) = (shared.streams.lock(), stream.try_clone()) {
        v.push((id, s));
    }
    let handshake = read_head(&mut stream);
    shared.handshaking.fetch_sub(1, Ordering::SeqCst);
    let peer = stream
        .peer_addr()
        .map_or_else(|_| "?".to_string(), |a| a.to_string());
    match handshake {
        Err(e) => {
            if !shared.stop.load(Ordering::SeqCst) {
                (shared.report)(&format!("openpi: {peer}: {e}"));
                respond(
                    &mut stream,
                    "400 Bad Request",
                    &format!("robottt-serve: {e}\n"),
                );
            }
        }
        Ok((head, rest)) => route(shared, stream, &peer, &head, rest),
    }
    if let Ok(mut v) = shared.streams.lock() {
        v.retain(|(i, _)| *i != id);
    }
}

fn route<C: Clock + Clone + Send + Sync + 'static>(
    shared: &Shared<C>,
    mut stream: TcpStream,
    peer: &str,
    head: &Head,
    rest: Vec<u8>,
) {
    if head.path == "/healthz" && head.method == "GET" {
        respond(&mut stream, "200 OK", "OK\n");
        return;
    }
    if !head.websocket {
        respond(
            &mut stream,
            "426 Upgrade Required",
            "robottt-serve: an openpi websocket endpoint (openpi_client.websocket_client_policy); \
             GET /healthz for health\n",
        );
        return;
    }
    let key = match (&head.key, head.method.as_str(), head.version.as_deref()) {
        (Some(k), "GET", Some("13")) if !k.is_empty() && k.len() <= 64 => k.clone(),
        _ => {
            respond(
                &mut stream,
                "400 Bad Request",
                "robottt-serve: a websocket upgrade needs GET, Sec-WebSocket-Key and \
                 Sec-WebSocket-Version: 13\n",
            );
            return;
        }
    };
    let Some(slot) = claim(&shared.active, shared.max_connections) else {
        let why = format!(
            "robottt-serve: all {} openpi connection(s) are in use (openpi_max_connections); \
             try again when one closes\n",
            shared.max_connections
        );
        (shared.report)(&format!("openpi: refused {peer}: {}", why.trim_end()));
        respond(&mut stream, "503 Service Unavailable", &why);
        return;
    };
    let accept = tungstenite::handshake::derive_accept_key(key.as_bytes());
    let r = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Accept: {accept}\r\n\r\n"
    );
    if stream.write_all(r.as_bytes()).is_err() {
        return;
    }
    let timeouts = stream
        .set_read_timeout(None)
        .and_then(|()| stream.set_write_timeout(Some(WRITE_TIMEOUT)))
        .and_then(|()| stream.set_nodelay(true));
    if let Err(e) = timeouts {
        (shared.report)(&format!("openpi: {peer}: socket options: {e}"));
        return;
    }
    let ws = Conn::new(stream, &rest, shared.max_message_bytes);
    let id = shared.next_session.fetch_add(1, Ordering::SeqCst);
    serve_ws(shared, ws, id, peer);
    drop(slot);
}

/// Close code 1011: the server could not serve the request (RFC 6455 §7.4.1).
pub const CLOSE_ERROR: u16 = 1011;
/// Close code 1002: a websocket protocol error.
pub const CLOSE_PROTOCOL: u16 = 1002;

/// Sends `reason` as a text frame, then close `code` (1011 for an observation not served),
/// and waits (bounded) for the client's close: what openpi's server does with an
/// exception. `readable`: false where the socket is mid-frame (a message over the limit, a
/// protocol error), so it is drained raw instead of read as frames.
fn close_with_error(ws: &mut Conn<TcpStream>, code: u16, reason: &str, readable: bool) {
    let mut text = reason.to_owned();
    if text.len() > MAX_ERROR_TEXT {
        let mut cut = MAX_ERROR_TEXT;
        while !text.is_char_boundary(cut) {
            cut -= 1;
        }
        text.truncate(cut);
    }
    let _ = ws.send_text(&text);
    let _ = ws.send_close(
        code,
        "robottt-serve: the observation was not served; the reason is in the previous frame",
    );
    let _ = ws.get_mut().set_read_timeout(Some(HANDSHAKE_TIMEOUT));
    if readable {
        for _ in 0..16 {
            match ws.read() {
                Ok(Message::Close(_)) | Err(WsError::Eof) => return,
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    // No close handshake (an oversized frame still arriving, say): read what the client
    // still sends, so that the socket ends with a FIN and the client reads the reason
    // rather than a reset.
    let stream = ws.get_mut();
    let _ = stream.set_read_timeout(Some(DRAIN_IDLE));
    let t0 = std::time::Instant::now();
    let mut sink = [0u8; 16 << 10];
    while t0.elapsed() < HANDSHAKE_TIMEOUT {
        match stream.read(&mut sink) {
            Ok(n) if n > 0 => {}
            _ => break,
        }
    }
}

fn serve_ws<C: Clock + Clone + Send + Sync + 'static>(
    shared: &Shared<C>,
    mut ws: Conn<TcpStream>,
    id: u64,
    peer: &str,
) {
    let report = |m: &str| (shared.report)(&format!("openpi: connection {id} ({peer}): {m}"));
    let mut session = match shared.factory.open(id) {
        Ok(s) => s,
        Err(e) => {
            report(&format!("cannot open a session: {e}"));
            close_with_error(
                &mut ws,
                CLOSE_ERROR,
                &format!("robottt-serve: cannot open a session: {e}"),
                true,
            );
            return;
        }
    };
    report("opened, a new episode");
    let clock = shared.factory.clock.clone();
    let end = if let Err(e) = ws.send_binary(&shared.factory.metadata) {
        format!("lost before the metadata was sent ({e})")
    } else {
        request_loop(shared, &mut ws, &mut session, &clock)
    };
    let server = session.server_quantiles().map_or("-".into(), |[a, b]| {
        format!("p50={} p99={}", fmt_ns(a), fmt_ns(b))
    });
    report(&format!(
        "{end}; {} server(frame in -> reply written) {server}",
        crate::run::stats_line(session.daemon())
    ));
    if let Err(e) = session.finish() {
        report(&format!("episode log: {e}"));
    }
}

/// Request/reply until the connection ends; returns how it ended.
fn request_loop<C: Clock + Clone + Send + Sync + 'static>(
    shared: &Shared<C>,
    ws: &mut Conn<TcpStream>,
    session: &mut Session<C>,
    clock: &C,
) -> String {
    loop {
        let frame = match ws.read() {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Text(_)) => {
                let why = "robottt-serve: a text frame; observations are binary msgpack frames";
                close_with_error(ws, CLOSE_ERROR, why, true);
                return format!("error, closed with 1011: {why}");
            }
            Ok(Message::Close(_)) => return "closed by the client".into(),
            Err(WsError::Eof) => return "closed".into(),
            Err(e @ WsError::TooLarge { .. }) => {
                let why = format!(
                    "robottt-serve: message too large ({e}); the limit is openpi_max_message_mib"
                );
                close_with_error(ws, CLOSE_ERROR, &why, false);
                return format!("error, closed with 1011: {e}");
            }
            Err(e @ WsError::Protocol(_)) => {
                close_with_error(ws, CLOSE_PROTOCOL, &format!("robottt-serve: {e}"), false);
                return format!("error, closed with 1002: {e}");
            }
            Err(_) if shared.stop.load(Ordering::SeqCst) => {
                return "closed: the daemon is stopping".into();
            }
            Err(e) => return format!("lost ({e})"),
        };
        let t_in = clock.now_ns();
        let cpu_in = thread_cpu_ns();
        // The frame borrows the connection's buffer, the reply the session's.
        let why = match session.handle(frame, t_in) {
            Ok(reply) => match ws.send_binary(reply) {
                Ok(()) => None,
                Err(e) => return format!("lost while replying ({e})"),
            },
            Err(e) => Some(e),
        };
        if let Some(e) = why {
            close_with_error(ws, CLOSE_ERROR, &format!("robottt-serve: {e}"), true);
            return format!("error, closed with 1011: {e}");
        }
        session.written(
            clock.now_ns().saturating_sub(t_in),
            thread_cpu_ns().saturating_sub(cpu_in),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::Shape;
    use crate::msgpack::{NdArray, Writer, decode};
    use robot_io::clock::SystemMonotonic;
    use robot_io::payload::ObservationSpec;
    use robot_io::robot::{ActionLayout, RobotModel};
    use std::collections::BTreeMap;
    use tungstenite::protocol::frame::coding::CloseCode;
    use tungstenite::{Message, WebSocket};

    const URDF: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/yam_bimanual.urdf"
    );

    /// The null policy (1 camera of 2 × 2, chunks of 2) on a free loopback port.
    fn server(max_connections: usize) -> Server<SystemMonotonic> {
        let layout =
            ActionLayout::yam_bimanual(&RobotModel::from_urdf_file(URDF).unwrap()).unwrap();
        let cams = vec!["cam0".to_string()];
        let template = Engine::null(Shape {
            spec: ObservationSpec {
                state_dim: 14,
                n_cams: 1,
                height: 2,
                width: 2,
            },
            horizon: 2,
            action_dim: 14,
            camera_names: cams.clone(),
        });
        let map = CameraMap::new(&BTreeMap::new(), &[], &cams).unwrap();
        let cfg = OpenpiConfig {
            listen: "127.0.0.1:0".parse().unwrap(),
            max_connections,
            max_message_bytes: 1 << 20,
            cameras: BTreeMap::new(),
            ignore_cameras: Vec::new(),
            reset_pose: None,
        };
        let factory = Factory {
            template,
            guard: ActionGuard::new(layout, vec![1.0; 14]).unwrap(),
            clock: SystemMonotonic,
            map: Arc::new(map),
            log: None,
            metadata: vec![0x80], // {}
            instruction: String::new(),
        };
        Server::start(&cfg, factory, Arc::new(|_: &str| {})).unwrap()
    }

    fn observation(state: &[f32]) -> Vec<u8> {
        let mut w = Writer::default();
        w.map(2).str("state").ndarray_f32(&[state.len()], state);
        w.str("images")
            .map(1)
            .str("cam0")
            .ndarray_u8(&[3, 2, 2], &[9; 12]);
        w.buf
    }

    type Client = WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

    fn connect(addr: SocketAddr) -> Client {
        let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
        assert_eq!(
            ws.read().unwrap(),
            Message::binary(vec![0x80u8]),
            "metadata first"
        );
        ws
    }

    #[test]
    fn request_reply_errors_refusal_and_health_over_loopback() {
        let srv = server(1);
        let addr = srv.local_addr();
        let mut ws = connect(addr);
        let q = [0.25f32; 14];
        ws.send(Message::binary(observation(&q))).unwrap();
        let Message::Binary(reply) = ws.read().unwrap() else {
            panic!("a binary reply")
        };
        let v = decode(&reply).unwrap();
        let actions = NdArray::from_value(&v.as_map().unwrap()[0].1)
            .unwrap()
            .unwrap();
        assert_eq!(
            (actions.shape.as_slice(), actions.to_f32().unwrap()),
            (&[2, 14][..], q.repeat(2))
        );
        // One connection at most: the next is refused with 503 and the reason.
        let e = tungstenite::connect(format!("ws://{addr}")).unwrap_err();
        match e {
            tungstenite::Error::Http(r) => {
                assert_eq!(r.status(), 503);
                let body = String::from_utf8_lossy(r.body().as_deref().unwrap_or_default());
                assert!(body.contains("openpi_max_connections"), "{body}");
            }
            other => panic!("{other:?}"),
        }
        // A bad observation: its reason as text, then close 1011.
        ws.send(Message::binary(observation(&q[..3]))).unwrap();
        match ws.read().unwrap() {
            Message::Text(t) => assert!(t.contains("state has 3 values"), "{t}"),
            other => panic!("{other:?}"),
        }
        match ws.read().unwrap() {
            Message::Close(Some(f)) => assert_eq!(f.code, CloseCode::Error),
            other => panic!("{other:?}"),
        }
        while ws.read().is_ok() {}
        // The slot is free again once that connection is gone.
        let t0 = std::time::Instant::now();
        let mut ws = loop {
            match tungstenite::connect(format!("ws://{addr}")) {
                Ok((mut ws, _)) => {
                    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
                    break ws;
                }
                Err(_) if t0.elapsed() < Duration::from_secs(10) => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => panic!("{e}"),
            }
        };
        ws.send(Message::binary(observation(&q))).unwrap();
        assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
        let mut h = TcpStream::connect(addr).unwrap();
        h.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut answer = String::new();
        h.read_to_string(&mut answer).unwrap();
        assert!(
            answer.starts_with("HTTP/1.1 200 OK") && answer.ends_with("OK\n"),
            "{answer}"
        );
        // Stopping closes the open connection.
        srv.stop();
        assert!(ws.read().is_err(), "the daemon closed it");
    }

    #[test]
    fn request_heads_are_parsed_and_bounded() {
        let up = b"GET /?x=1 HTTP/1.1\r\nHost: a\r\nUpgrade: WebSocket\r\n\
                   Connection: keep-alive, Upgrade\r\nSec-WebSocket-Key: abc==\r\n\
                   Sec-WebSocket-Version: 13\r\n\r\nrest";
        let (h, len) = parse_head(up).unwrap().unwrap();
        assert_eq!((h.method.as_str(), h.path.as_str()), ("GET", "/"));
        assert!(h.websocket);
        assert_eq!(
            (h.key.as_deref(), h.version.as_deref()),
            (Some("abc=="), Some("13"))
        );
        assert_eq!(&up[len..], b"rest");
        let (h, _) = parse_head(b"GET /healthz HTTP/1.1\r\n\r\n")
            .unwrap()
            .unwrap();
        assert_eq!(h.path, "/healthz");
        assert!(!h.websocket);
        assert_eq!(parse_head(b"GET / HTTP/1.1\r\nHost:").unwrap(), None);
        assert!(parse_head(b"\x16\x03\x01 tls hello").is_err());
    }

    /// A raw client: the upgrade by hand, then the metadata frame read off.
    fn raw_client(addr: SocketAddr) -> TcpStream {
        let mut c = TcpStream::connect(addr).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        c.write_all(
            b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
              Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        )
        .unwrap();
        let mut head = Vec::new();
        let mut b = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") {
            c.read_exact(&mut b).unwrap();
            head.push(b[0]);
        }
        let head = String::from_utf8(head).unwrap();
        assert!(head.starts_with("HTTP/1.1 101"), "{head}");
        assert!(
            head.contains("s3pPLMBiTxaQ9kYGzzhZRbK+xOo="),
            "RFC 6455's example key"
        );
        let mut meta = [0u8; 3];
        c.read_exact(&mut meta).unwrap();
        assert_eq!(meta, [0x82, 1, 0x80], "the metadata frame, unmasked");
        c
    }

    /// The server's frames until it closes: (opcode, payload).
    fn server_frames(c: &mut TcpStream) -> Vec<(u8, Vec<u8>)> {
        let mut all = Vec::new();
        let _ = c.read_to_end(&mut all);
        let mut out = Vec::new();
        let mut at = 0;
        while at + 2 <= all.len() {
            let (op, n) = (all[at] & 0x0F, usize::from(all[at + 1] & 0x7F));
            assert!(n < 126, "short frames only here");
            out.push((op, all[at + 2..at + 2 + n].to_vec()));
            at += 2 + n;
        }
        out
    }

    #[test]
    fn fragments_and_pings_are_served_and_a_protocol_error_closes_with_1002() {
        use super::super::ws::client_frame;
        let srv = server(1);
        let mut c = raw_client(srv.local_addr());
        // One observation in three fragments with a ping between them: a pong, then the reply.
        let obs = observation(&[0.25f32; 14]);
        let m = [3, 1, 4, 1];
        let mut frames = client_frame(0x02, &obs[..10], m);
        frames.extend(client_frame(0x89, b"hi", m));
        frames.extend(client_frame(0x00, &obs[10..40], m));
        frames.extend(client_frame(0x80, &obs[40..], m));
        c.write_all(&frames).unwrap();
        let mut pong = [0u8; 4];
        c.read_exact(&mut pong).unwrap();
        assert_eq!(pong, [0x8A, 2, b'h', b'i']);
        let mut head = [0u8; 2];
        c.read_exact(&mut head).unwrap();
        assert_eq!(head[0], 0x82, "a final binary reply");
        let n = match head[1] {
            126 => {
                let mut l = [0u8; 2];
                c.read_exact(&mut l).unwrap();
                usize::from(u16::from_be_bytes(l))
            }
            n => usize::from(n),
        };
        let mut reply = vec![0u8; n];
        c.read_exact(&mut reply).unwrap();
        let v = decode(&reply).unwrap();
        assert!(
            v.as_map()
                .unwrap()
                .iter()
                .any(|(k, _)| *k == crate::msgpack::Value::Str("actions"))
        );
        // An unmasked frame: its reason as text, then close 1002.
        c.write_all(&[0x82, 1, 0]).unwrap();
        let got = server_frames(&mut c);
        assert_eq!(got.len(), 2, "{got:?}");
        assert_eq!(got[0].0, 0x1);
        let text = String::from_utf8(got[0].1.clone()).unwrap();
        assert!(text.contains("an unmasked frame from a client"), "{text}");
        assert_eq!(
            (got[1].0, &got[1].1[..2]),
            (0x8, &1002u16.to_be_bytes()[..])
        );
        srv.stop();
    }

    #[test]
    fn slots_are_counted_and_given_back() {
        let active = AtomicUsize::new(0);
        let a = claim(&active, 2).unwrap();
        let b = claim(&active, 2).unwrap();
        assert!(claim(&active, 2).is_none());
        drop(a);
        let c = claim(&active, 2).unwrap();
        drop((b, c));
        assert_eq!(active.load(Ordering::SeqCst), 0);
    }
}
