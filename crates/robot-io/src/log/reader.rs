//! [`EpisodeReader`]: streams an episode log back, complete steps only, and survives a
//! file cut off by a crash.
//!
//! The reader walks the file linearly (it never needs the summary section) with every
//! chunk's CRC checked before any of its messages is used, so a file cut inside a chunk
//! yields exactly the steps of the complete chunks before the cut.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, ErrorKind, Read, Seek, SeekFrom};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use mcap::McapError;
use mcap::records::{Record, op};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::limits::MAX_RECORD;
use super::messages::{self, ENCODING, Kind};
use super::{
    EpisodeMeta, META_RECORD, Outcome, Source, Step, StepFlags, TOPIC_ACTION_APPLIED,
    TOPIC_ACTION_CHUNK, TOPIC_CAMERA_PREFIX, TOPIC_LATENCY, TOPIC_STATE, TOPIC_STEP,
};
use crate::error::{Error, Result};

/// Most bytes given to the MCAP reader per read request.
const READ_PIECE: usize = 1 << 20;

/// Most schemas plus channels a log may declare (ours has at most 6 + MAX_CAMERAS).
const MAX_DECLARATIONS: usize = 256;

/// Why a log ended early: the file was cut (a crash, a full disk) and has no summary.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// Complete steps read before the cut.
    pub steps_read: u64,
    /// What was found at the cut, e.g. "file ends inside a chunk".
    pub reason: String,
}

impl std::fmt::Display for Truncation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "truncated after {} steps: {}",
            self.steps_read, self.reason
        )
    }
}

/// Where a channel's messages go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Route {
    State,
    Camera(usize),
    Chunk,
    Applied,
    Step,
    Latency,
    /// A channel this version does not know: its messages are skipped.
    Ignore,
}

/// One record of the file, copied out of the MCAP reader's buffer.
enum Ev {
    Metadata(String, BTreeMap<String, String>),
    Schema {
        id: u16,
        name: String,
        encoding: String,
    },
    Channel(mcap::records::Channel),
    Message(mcap::records::MessageHeader, Vec<u8>),
    DataEnd,
    Other,
    /// The end magic was read: the file is whole.
    End,
}

/// A step being assembled from its channels.
struct Partial {
    index: u64,
    stamp_ns: u64,
    state: Option<Vec<f32>>,
    images: Vec<u8>,
    cams_seen: Vec<bool>,
    chunk: Option<Vec<f32>>,
    applied: Option<Vec<f32>>,
    latency: Option<u64>,
}

/// Reads an episode log step by step.
///
/// ```no_run
/// # fn main() -> robot_io::Result<()> {
/// let mut r = robot_io::log::EpisodeReader::open("episode.mcap")?;
/// while let Some(step) = r.next_step()? {
///     let _ = step.state;
/// }
/// if let Some(t) = r.truncation() {
///     // the file was cut; every complete chunk was read
///     let _ = t.steps_read;
/// }
/// # Ok(()) }
/// ```
pub struct EpisodeReader<R: Read + Seek = BufReader<File>> {
    source: R,
    linear: LinearReader,
    meta: EpisodeMeta,
    outcome: Option<Outcome>,
    claimed_steps: Option<u64>,
    schemas: HashMap<u16, (String, String)>,
    channels: HashMap<u16, Route>,
    counts: BTreeMap<u16, (String, u64)>,
    pending: Option<Partial>,
    steps_read: u64,
    /// Time of the last complete step (steps never go back in time).
    last_stamp: Option<u64>,
    in_summary: bool,
    /// The file ends with the MCAP end magic (its writer closed it).
    closed: bool,
    done: bool,
    truncation: Option<Truncation>,
}

impl EpisodeReader<BufReader<File>> {
    /// Opens `path` and reads up to its `robottt.episode` metadata record.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|source| Error::Io {
            action: "open",
            path: path.to_owned(),
            source,
        })?;
        Self::new(BufReader::with_capacity(1 << 16, file))
    }
}

/// MCAP magic, at both ends of a whole file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

fn ends_with_magic<R: Read + Seek>(source: &mut R) -> std::io::Result<bool> {
    let start = source.stream_position()?;
    let len = source.seek(SeekFrom::End(0))?;
    let closed = if len >= start + 16 {
        source.seek(SeekFrom::End(-8))?;
        let mut tail = [0u8; 8];
        source.read_exact(&mut tail)?;
        &tail == MAGIC
    } else {
        false
    };
    source.seek(SeekFrom::Start(start))?;
    Ok(closed)
}

/// Why the next record could not be had.
enum PumpError {
    /// The MCAP reader's error (a cut is `UnexpectedEof`).
    Mcap(McapError),
    /// A whole record that is malformed: a length prefix inside it points past its end,
    /// or the MCAP library panicked on it.
    Malformed(String),
}

impl From<McapError> for PumpError {
    fn from(e: McapError) -> Self {
        Self::Mcap(e)
    }
}

/// A cursor over a record body that checks length prefixes (see [`check_lengths`]).
struct Lengths<'a> {
    data: &'a [u8],
    pos: usize,
}

impl Lengths<'_> {
    fn skip(&mut self, n: usize) -> std::result::Result<(), String> {
        match self.pos.checked_add(n).filter(|e| *e <= self.data.len()) {
            Some(end) => {
                self.pos = end;
                Ok(())
            }
            None => Err(format!(
                "a field of {n} bytes at byte {} of a {}-byte record",
                self.pos,
                self.data.len()
            )),
        }
    }

    fn u32_len(&mut self) -> std::result::Result<usize, String> {
        let at = self.pos;
        self.skip(4)?;
        let b = &self.data[at..at + 4];
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    }

    /// A `u32`-length-prefixed string or byte array.
    fn prefixed(&mut self) -> std::result::Result<(), String> {
        let n = self.u32_len()?;
        self.skip(n)
    }

    /// A map of strings: its `u32` byte length, then every key and value inside it.
    fn string_map(&mut self) -> std::result::Result<(), String> {
        let n = self.u32_len()?;
        let end = self.pos;
        self.skip(n)?;
        let mut inner = Lengths {
            data: &self.data[end..end + n],
            pos: 0,
        };
        while inner.pos < inner.data.len() {
            inner.prefixed()?;
            inner.prefixed()?;
        }
        Ok(())
    }
}

/// Checks that every length prefix inside a record the reader parses fits in the record:
/// the mcap crate allocates a string or a map from its prefix before reading it, so a
/// 4 GiB claim in a tiny record was a 4 GiB allocation (found by fuzzing,
/// docs/reliability.md "Fuzzing").
fn check_lengths(opcode: u8, data: &[u8]) -> std::result::Result<(), String> {
    let mut r = Lengths { data, pos: 0 };
    match opcode {
        op::SCHEMA => {
            r.skip(2)?;
            r.prefixed()?;
            r.prefixed()?;
            r.prefixed()
        }
        op::CHANNEL => {
            r.skip(4)?;
            r.prefixed()?;
            r.prefixed()?;
            r.string_map()
        }
        op::METADATA => {
            r.prefixed()?;
            r.string_map()
        }
        _ => Ok(()),
    }
}

/// The text of a caught panic.
fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic".into())
}

/// The next record of the episode. Only the records the reader uses are parsed (after
/// [`check_lengths`]); the others (indexes, statistics, attachments) are skipped
/// unparsed. A panic of the mcap crate on crafted bytes is contained here and reported
/// as a malformed record (docs/reliability.md "Fuzzing").
fn pump<R: Read>(source: &mut R, linear: &mut LinearReader) -> std::result::Result<Ev, PumpError> {
    loop {
        let lin = &mut *linear;
        // Moved in, so the closure is FnOnce and the event may borrow the reader.
        let next = catch_unwind(AssertUnwindSafe(move || {
            let lin = lin;
            lin.next_event()
        }));
        let event = match next {
            Ok(Some(event)) => event?,
            Ok(None) => return Ok(Ev::End),
            Err(p) => {
                return Err(PumpError::Malformed(format!(
                    "the MCAP reader failed: {}",
                    panic_text(p.as_ref())
                )));
            }
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
                // In pieces: a record's claimed length is then buffered only as its bytes
                // arrive, not zero-filled up front (a 5 KB file claiming a 256 MiB record
                // cost a 256 MiB buffer; found by fuzzing, docs/reliability.md).
                let piece = need.min(READ_PIECE);
                let n = loop {
                    match source.read(linear.insert(piece)) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                        Err(e) => return Err(McapError::Io(e).into()),
                    }
                };
                linear.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                if !matches!(
                    opcode,
                    op::METADATA | op::SCHEMA | op::CHANNEL | op::MESSAGE | op::DATA_END
                ) {
                    return Ok(Ev::Other);
                }
                check_lengths(opcode, data).map_err(|reason| {
                    PumpError::Malformed(format!("record {opcode:#04x}: {reason}"))
                })?;
                let parsed = catch_unwind(AssertUnwindSafe(|| mcap::parse_record(opcode, data)))
                    .map_err(|p| {
                        PumpError::Malformed(format!(
                            "record {opcode:#04x}: the MCAP parser failed: {}",
                            panic_text(p.as_ref())
                        ))
                    })?;
                return Ok(match parsed? {
                    Record::Metadata(m) => Ev::Metadata(m.name, m.metadata),
                    Record::Schema { header, .. } => Ev::Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                    },
                    Record::Channel(c) => Ev::Channel(c),
                    Record::Message { header, data } => Ev::Message(header, data.into_owned()),
                    Record::DataEnd(_) => Ev::DataEnd,
                    _ => Ev::Other,
                });
            }
        }
    }
}

impl<R: Read + Seek> EpisodeReader<R> {
    /// Starts reading a log from any seekable byte source; reads up to the metadata record.
    ///
    /// The source is seeked once to its end to see whether the file was closed (ends with
    /// the MCAP magic): in a file that was not, a failure after the last complete chunk
    /// is the chunk a crash tore (its header still holds the writer's placeholders) and
    /// is reported as a [`Truncation`]; in a closed file it is [`Error::Corrupt`].
    ///
    /// Fails with [`Error::NotAnEpisodeLog`] on a bad magic, a corrupt MCAP header, or a
    /// file without a `robottt.episode` record before its first message, and with
    /// [`Error::UnsupportedVersion`] / [`Error::Metadata`] / [`Error::Limit`] on a bad record.
    pub fn new(mut source: R) -> Result<Self> {
        let closed = ends_with_magic(&mut source).map_err(Error::Read)?;
        let options = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(MAX_RECORD);
        let mut linear = LinearReader::new_with_options(options);
        let meta = loop {
            match pump(&mut source, &mut linear) {
                Ok(Ev::Metadata(name, map)) if name == META_RECORD => {
                    break messages::meta_from_map(&map)?;
                }
                Ok(Ev::Metadata(..)) | Ok(Ev::Other) => {}
                Ok(Ev::Schema { .. }) | Ok(Ev::Channel(_)) | Ok(Ev::Message(..)) => {
                    return Err(Error::NotAnEpisodeLog(format!(
                        "no {META_RECORD:?} metadata record before the first schema, channel or message"
                    )));
                }
                Ok(Ev::DataEnd) | Ok(Ev::End) => {
                    return Err(Error::NotAnEpisodeLog(format!(
                        "the file has no {META_RECORD:?} metadata record"
                    )));
                }
                Err(PumpError::Mcap(McapError::UnexpectedEof)) => {
                    return Err(Error::NotAnEpisodeLog(format!(
                        "the file ends before its {META_RECORD:?} metadata record (truncated header)"
                    )));
                }
                Err(PumpError::Mcap(McapError::BadMagic)) => {
                    return Err(Error::NotAnEpisodeLog("bad magic: not an MCAP file".into()));
                }
                Err(PumpError::Mcap(e)) => {
                    return Err(Error::NotAnEpisodeLog(format!("corrupt MCAP header: {e}")));
                }
                Err(PumpError::Malformed(reason)) => {
                    return Err(Error::NotAnEpisodeLog(format!(
                        "corrupt MCAP header: {reason}"
                    )));
                }
            }
        };
        Ok(Self {
            source,
            linear,
            meta,
            outcome: None,
            claimed_steps: None,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            counts: BTreeMap::new(),
            pending: None,
            steps_read: 0,
            last_stamp: None,
            in_summary: false,
            closed,
            done: false,
            truncation: None,
        })
    }

    /// The episode's metadata.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// The outcome, once the closing metadata record has been read (after the last step);
    /// `None` before that, and for an episode that was never finished.
    pub fn outcome(&self) -> Option<&Outcome> {
        self.outcome.as_ref()
    }

    /// Complete steps read so far.
    pub fn steps_read(&self) -> u64 {
        self.steps_read
    }

    /// Set when the file turned out to be cut off (after the last step was returned).
    pub fn truncation(&self) -> Option<&Truncation> {
        self.truncation.as_ref()
    }

    /// Messages read so far per channel: (topic, count), in channel-id order.
    pub fn channel_counts(&self) -> Vec<(String, u64)> {
        self.counts.values().cloned().collect()
    }

    fn corrupt(&mut self, reason: String) -> Error {
        self.done = true;
        Error::Corrupt {
            steps_read: self.steps_read,
            reason,
        }
    }

    fn route_for(&self, c: &mcap::records::Channel) -> std::result::Result<Route, String> {
        let (route, kind) = if c.topic == TOPIC_STATE {
            (Route::State, Kind::State)
        } else if c.topic == TOPIC_ACTION_CHUNK {
            (Route::Chunk, Kind::ActionChunk)
        } else if c.topic == TOPIC_ACTION_APPLIED {
            (Route::Applied, Kind::ActionApplied)
        } else if c.topic == TOPIC_STEP {
            (Route::Step, Kind::Step)
        } else if c.topic == TOPIC_LATENCY {
            (Route::Latency, Kind::Latency)
        } else if let Some(name) = c.topic.strip_prefix(TOPIC_CAMERA_PREFIX) {
            match self.meta.camera_names.iter().position(|n| n == name) {
                Some(i) => (Route::Camera(i), Kind::Camera),
                None => return Ok(Route::Ignore),
            }
        } else {
            return Ok(Route::Ignore);
        };
        let Some((name, encoding)) = self.schemas.get(&c.schema_id) else {
            return Err(format!(
                "channel {} refers to unknown schema {}",
                c.topic, c.schema_id
            ));
        };
        if name != kind.schema_name() || encoding != ENCODING || c.message_encoding != ENCODING {
            return Err(format!(
                "channel {} has schema {name:?} ({encoding}, messages {}), expected {:?} (protobuf)",
                c.topic,
                c.message_encoding,
                kind.schema_name()
            ));
        }
        Ok(route)
    }

    /// The partial step a message of `h` belongs to: the pending one, or a new one if the
    /// message starts the next step; steps arrive whole and in order.
    fn pending_for(&mut self, h: &mcap::records::MessageHeader) -> Result<Partial> {
        let seq = u64::from(h.sequence);
        let p = match self.pending.take() {
            Some(p) if p.index == seq => p,
            Some(p) => {
                return Err(Error::Decode(format!(
                    "step {} is incomplete: the next message belongs to step {seq}",
                    p.index
                )));
            }
            // A step before the previous one in time is damage: the writer refuses it,
            // so `recover` could not copy it (found by fuzzing, docs/reliability.md).
            None if self.last_stamp.is_some_and(|t| h.log_time < t) => {
                return Err(Error::Decode(format!(
                    "step {seq} at {} ns is before the previous step's {} ns",
                    h.log_time,
                    self.last_stamp.unwrap_or(0)
                )));
            }
            None if seq == self.steps_read => Partial {
                index: seq,
                stamp_ns: h.log_time,
                state: None,
                images: Vec::new(),
                cams_seen: vec![false; self.meta.camera_names.len()],
                chunk: None,
                applied: None,
                latency: None,
            },
            None => {
                return Err(Error::Decode(format!(
                    "message of step {seq} where step {} was expected",
                    self.steps_read
                )));
            }
        };
        if h.log_time != p.stamp_ns {
            return Err(Error::Decode(format!(
                "step {seq}: messages at {} ns and {} ns",
                p.stamp_ns, h.log_time
            )));
        }
        Ok(p)
    }

    /// Adds one message to the pending step; returns the step when `/step` completes it.
    fn on_message(
        &mut self,
        route: Route,
        h: &mcap::records::MessageHeader,
        data: &[u8],
    ) -> Result<Option<Step>> {
        let seq = u64::from(h.sequence);
        let mut p = self.pending_for(h)?;
        let m = &self.meta;
        let dup = |what: &str| Error::Decode(format!("step {seq}: two {what} messages"));
        match route {
            Route::State => {
                if p.state.is_some() {
                    return Err(dup(TOPIC_STATE));
                }
                p.state = Some(messages::decode_joint_vector(
                    data,
                    m.state_dim as usize,
                    "state",
                )?);
            }
            Route::Camera(i) => {
                // Cameras arrive in metadata order, so their bytes concatenate in order.
                let expected = p.cams_seen.iter().take_while(|s| **s).count();
                if i != expected {
                    return Err(Error::Decode(format!(
                        "step {seq}: camera {:?} out of order",
                        m.camera_names.get(i).map_or("?", String::as_str)
                    )));
                }
                messages::decode_image(data, m.image_width, m.image_height, &mut p.images)?;
                p.cams_seen[i] = true;
            }
            Route::Chunk => {
                if p.chunk.is_some() {
                    return Err(dup(TOPIC_ACTION_CHUNK));
                }
                if m.action_horizon == 0 {
                    return Err(Error::Decode(format!(
                        "step {seq}: action chunk but action_horizon is 0"
                    )));
                }
                p.chunk = Some(messages::decode_chunk(
                    data,
                    m.action_horizon,
                    m.action_dim,
                )?);
            }
            Route::Applied => {
                if p.applied.is_some() {
                    return Err(dup(TOPIC_ACTION_APPLIED));
                }
                p.applied = Some(messages::decode_joint_vector(
                    data,
                    m.action_dim as usize,
                    "applied action",
                )?);
            }
            Route::Latency => {
                if p.latency.is_some() {
                    return Err(dup(TOPIC_LATENCY));
                }
                p.latency = Some(messages::decode_latency(data)?);
            }
            Route::Ignore => {}
            Route::Step => {
                let step = finish_step(&mut p, data, seq, m)?;
                self.steps_read += 1;
                self.last_stamp = Some(step.stamp_ns);
                return Ok(Some(step));
            }
        }
        self.pending = Some(p);
        Ok(None)
    }

    /// A read error of the MCAP stream: a clean cut (the file ends inside a record, or
    /// an unclosed file's last chunk is incomplete) ends the episode with its
    /// [`Truncation`] (`Ok`); anything else is corruption.
    fn on_read_error(&mut self, e: McapError) -> Result<()> {
        self.done = true;
        let reason = match e {
            McapError::UnexpectedEof => {
                if self.in_summary {
                    "file ends inside the summary section (every step is present)".to_owned()
                } else if let Some(p) = &self.pending {
                    format!(
                        "file ends inside a chunk or record; step {} was incomplete",
                        p.index
                    )
                } else {
                    "file ends inside a chunk or record, before the summary".to_owned()
                }
            }
            e if !self.closed => format!(
                "the file was not closed (no end magic) and its last chunk is incomplete ({e})"
            ),
            e => return Err(self.corrupt(e.to_string())),
        };
        self.pending = None;
        self.truncation = Some(Truncation {
            steps_read: self.steps_read,
            reason,
        });
        Ok(())
    }

    /// A channel declaration: routed by topic and schema, at most one channel a topic.
    fn on_channel(&mut self, c: mcap::records::Channel) -> Result<()> {
        if self.schemas.len() + self.channels.len() >= MAX_DECLARATIONS {
            return Err(self.corrupt(format!("more than {MAX_DECLARATIONS} schemas and channels")));
        }
        let route = self.route_for(&c).map_err(|reason| self.corrupt(reason))?;
        let taken = self
            .channels
            .values()
            .any(|r| *r == route && route != Route::Ignore);
        if taken && self.channels.get(&c.id) != Some(&route) {
            return Err(self.corrupt(format!("two channels for topic {}", c.topic)));
        }
        self.channels.insert(c.id, route);
        self.counts.entry(c.id).or_insert((c.topic, 0));
        Ok(())
    }

    /// The end of the file: no step may be left incomplete, and the closing record's
    /// step count must match the steps read.
    fn on_end(&mut self) -> Result<()> {
        self.done = true;
        if let Some(p) = self.pending.take() {
            return Err(self.corrupt(format!("the file ends with step {} incomplete", p.index)));
        }
        if let Some(n) = self.claimed_steps
            && n != self.steps_read
        {
            return Err(self.corrupt(format!(
                "the closing metadata record counts {n} steps, the file holds {}",
                self.steps_read
            )));
        }
        Ok(())
    }

    /// The next complete step; `Ok(None)` at the end of the episode, or at a cut (then
    /// [`truncation`](Self::truncation) says where). A damaged file (bad chunk CRC,
    /// malformed message, inconsistent step) gives [`Error::Corrupt`] and ends the stream.
    pub fn next_step(&mut self) -> Result<Option<Step>> {
        while !self.done {
            let ev = match pump(&mut self.source, &mut self.linear) {
                Ok(ev) => ev,
                Err(PumpError::Mcap(e)) => {
                    self.on_read_error(e)?;
                    return Ok(None);
                }
                Err(PumpError::Malformed(reason)) => return Err(self.corrupt(reason)),
            };
            if self.in_summary && !matches!(ev, Ev::End) {
                continue;
            }
            match ev {
                Ev::Schema { id, name, encoding } => {
                    if self.schemas.len() + self.channels.len() >= MAX_DECLARATIONS {
                        return Err(self.corrupt(format!(
                            "more than {MAX_DECLARATIONS} schemas and channels"
                        )));
                    }
                    self.schemas.insert(id, (name, encoding));
                }
                Ev::Channel(c) => self.on_channel(c)?,
                Ev::Message(h, data) => {
                    let Some(route) = self.channels.get(&h.channel_id).copied() else {
                        return Err(
                            self.corrupt(format!("message on undeclared channel {}", h.channel_id))
                        );
                    };
                    if let Some((_, n)) = self.counts.get_mut(&h.channel_id) {
                        *n += 1;
                    }
                    match self.on_message(route, &h, &data) {
                        Ok(Some(step)) => return Ok(Some(step)),
                        Ok(None) => {}
                        Err(e) => return Err(self.corrupt(e.to_string())),
                    }
                }
                Ev::Metadata(name, map) if name == META_RECORD => {
                    match messages::outcome_from_map(&map) {
                        Ok(Some((o, steps))) => {
                            self.outcome = Some(o);
                            self.claimed_steps = Some(steps);
                        }
                        Ok(None) => {}
                        Err(e) => return Err(self.corrupt(e.to_string())),
                    }
                }
                Ev::Metadata(..) | Ev::Other => {}
                Ev::DataEnd => self.in_summary = true,
                Ev::End => self.on_end()?,
            }
        }
        Ok(None)
    }

    /// Reads every remaining step into flat arrays (see [`EpisodeData`]).
    pub fn read_all(mut self) -> Result<EpisodeData> {
        let mut d = EpisodeData::empty(self.meta.clone());
        while let Some(step) = self.next_step()? {
            d.push(step);
        }
        d.outcome = self.outcome;
        d.truncation = self.truncation;
        Ok(d)
    }
}

impl<R: Read + Seek> Iterator for EpisodeReader<R> {
    type Item = Result<Step>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_step().transpose()
    }
}

/// A whole episode as flat arrays, indexed by step first (the layout of Python's
/// `robottt.data.Episode`). Missing optional channels are zeros with a `has_*` flag.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeData {
    /// The metadata record.
    pub meta: EpisodeMeta,
    /// The outcome; `None` if the episode was never finished (or the file was cut).
    pub outcome: Option<Outcome>,
    /// Set when the file was cut off: the steps here are those of its complete chunks.
    pub truncation: Option<Truncation>,
    /// Number of steps T.
    pub len: usize,
    /// Step time in ns, `[T]`.
    pub stamp_ns: Vec<u64>,
    /// Camera frames, uint8 `[T, n_cams, height, width, 3]`.
    pub images: Vec<u8>,
    /// Proprioception, `[T, state_dim]` (rad, grippers in [0, 1]).
    pub state: Vec<f32>,
    /// Applied joint target, `[T, action_dim]` (rad, grippers in [0, 1]); zeros where
    /// `has_action` is false.
    pub action: Vec<f32>,
    /// Whether step t logged `/action/applied`, `[T]`.
    pub has_action: Vec<bool>,
    /// Action chunks, `[T, action_horizon, action_dim]` (empty when `action_horizon` is 0);
    /// zeros where `has_action_chunk` is false.
    pub action_chunk: Vec<f32>,
    /// Whether step t logged `/action/chunk`, `[T]`.
    pub has_action_chunk: Vec<bool>,
    /// Episode-start flags, `[T]`.
    pub is_first: Vec<bool>,
    /// Context-only flags, `[T]`.
    pub context_only: Vec<bool>,
    /// Supervision flags, `[T]`.
    pub supervise: Vec<bool>,
    /// Source codes ([`Source::code`]), `[T]`.
    pub source: Vec<u8>,
    /// Task stage, `[T]`.
    pub stage: Vec<i32>,
    /// Policy latency in ns, `[T]`; 0 where `has_latency` is false.
    pub latency_ns: Vec<u64>,
    /// Whether step t logged `/policy/latency`, `[T]`.
    pub has_latency: Vec<bool>,
}

impl EpisodeData {
    fn empty(meta: EpisodeMeta) -> Self {
        Self {
            meta,
            outcome: None,
            truncation: None,
            len: 0,
            stamp_ns: Vec::new(),
            images: Vec::new(),
            state: Vec::new(),
            action: Vec::new(),
            has_action: Vec::new(),
            action_chunk: Vec::new(),
            has_action_chunk: Vec::new(),
            is_first: Vec::new(),
            context_only: Vec::new(),
            supervise: Vec::new(),
            source: Vec::new(),
            stage: Vec::new(),
            latency_ns: Vec::new(),
            has_latency: Vec::new(),
        }
    }

    fn push(&mut self, s: Step) {
        let a = self.meta.action_dim as usize;
        let chunk = self.meta.action_horizon as usize * a;
        self.len += 1;
        self.stamp_ns.push(s.stamp_ns);
        self.images.extend_from_slice(&s.images);
        self.state.extend_from_slice(&s.state);
        self.has_action.push(s.action_applied.is_some());
        match s.action_applied {
            Some(v) => self.action.extend_from_slice(&v),
            None => self.action.resize(self.action.len() + a, 0.0),
        }
        self.has_action_chunk.push(s.action_chunk.is_some());
        match s.action_chunk {
            Some(v) => self.action_chunk.extend_from_slice(&v),
            None => self
                .action_chunk
                .resize(self.action_chunk.len() + chunk, 0.0),
        }
        self.is_first.push(s.flags.is_first);
        self.context_only.push(s.flags.context_only);
        self.supervise.push(s.flags.supervise);
        self.source.push(s.source.code());
        self.stage.push(s.stage);
        self.has_latency.push(s.latency_ns.is_some());
        self.latency_ns.push(s.latency_ns.unwrap_or(0));
    }

    /// Whether the file was cut off.
    pub fn truncated(&self) -> bool {
        self.truncation.is_some()
    }

    /// Step `t` as a [`Step`] (copies), if `t < len` and the arrays hold it.
    pub fn step(&self, t: usize) -> Option<Step> {
        let m = &self.meta;
        let (sd, ad) = (m.state_dim as usize, m.action_dim as usize);
        let img = m.camera_names.len() * m.image_height as usize * m.image_width as usize * 3;
        let ch = m.action_horizon as usize * ad;
        let slice = |v: &[f32], n: usize| v.get(t * n..(t + 1) * n).map(<[f32]>::to_vec);
        let chunk = if *self.has_action_chunk.get(t)? {
            Some(slice(&self.action_chunk, ch)?)
        } else {
            None
        };
        let applied = if *self.has_action.get(t)? {
            Some(slice(&self.action, ad)?)
        } else {
            None
        };
        Some(Step {
            index: t as u64,
            stamp_ns: *self.stamp_ns.get(t)?,
            state: slice(&self.state, sd)?,
            images: self.images.get(t * img..(t + 1) * img)?.to_vec(),
            action_chunk: chunk,
            action_applied: applied,
            flags: StepFlags {
                is_first: *self.is_first.get(t)?,
                context_only: *self.context_only.get(t)?,
                supervise: *self.supervise.get(t)?,
            },
            source: Source::from_code(u64::from(*self.source.get(t)?))?,
            stage: *self.stage.get(t)?,
            latency_ns: if *self.has_latency.get(t)? {
                Some(*self.latency_ns.get(t)?)
            } else {
                None
            },
        })
    }
}

/// Reads a whole episode log: [`EpisodeReader::open`] then [`EpisodeReader::read_all`].
pub fn read_episode(path: impl AsRef<Path>) -> Result<EpisodeData> {
    EpisodeReader::open(path)?.read_all()
}

/// The `/step` message that closes step `seq`: the step, once its state and every camera
/// are there (docs/episode-log.md).
fn finish_step(p: &mut Partial, data: &[u8], seq: u64, m: &EpisodeMeta) -> Result<Step> {
    let s = messages::decode_step(data)?;
    if s.index != seq {
        return Err(Error::Decode(format!(
            "/step says index {} in step {seq}",
            s.index
        )));
    }
    let Some(state) = p.state.take() else {
        return Err(Error::Decode(format!(
            "step {seq} has no {TOPIC_STATE} message"
        )));
    };
    if let Some(i) = p.cams_seen.iter().position(|s| !s) {
        return Err(Error::Decode(format!(
            "step {seq} has no image from camera {:?}",
            m.camera_names[i]
        )));
    }
    Ok(Step {
        index: seq,
        stamp_ns: p.stamp_ns,
        state,
        images: std::mem::take(&mut p.images),
        action_chunk: p.chunk.take(),
        action_applied: p.applied.take(),
        flags: s.flags,
        source: s.source,
        stage: s.stage,
        latency_ns: p.latency,
    })
}
