//! [`EpisodeWriter`]: one MCAP file per episode, written step by step.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use mcap::records::{MessageHeader, Metadata};

use super::limits::MAX_CHUNK_SIZE;
use super::messages::{self, ENCODING, Kind, StepMsg};
use super::{
    EpisodeMeta, META_RECORD, Outcome, StepRecord, TOPIC_ACTION_APPLIED, TOPIC_ACTION_CHUNK,
    TOPIC_CAMERA_PREFIX, TOPIC_LATENCY, TOPIC_STATE, TOPIC_STEP,
};
use crate::error::{Error, Result};

/// Tuning of the writer's crash behaviour and compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    /// Target uncompressed chunk size in bytes (a chunk closes once it is over this).
    /// Default 256 KiB: at 30 Hz with three 64×64 cameras a chunk holds about 7 steps.
    pub chunk_size: u64,
    /// Close the current chunk and flush the file every this many steps, so a crash
    /// loses at most this many steps. `None` (default): once per second of episode time,
    /// `max(1, round(fps))` steps.
    pub flush_every_steps: Option<u32>,
    /// zstd level; 0 is zstd's default (3).
    pub compression_level: u32,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_size: 256 * 1024,
            flush_every_steps: None,
            compression_level: 0,
        }
    }
}

struct Channels {
    state: u16,
    cameras: Vec<u16>,
    chunk: u16,
    applied: u16,
    step: u16,
    latency: u16,
}

/// Writes one episode to MCAP (see docs/episode-log.md).
///
/// Per step it writes, all with `log_time = publish_time = stamp_ns` and
/// `sequence = step index`: `/observation/state`, `/camera/<name>` for each camera,
/// `/action/chunk` and `/action/applied` if given, `/policy/latency` if given, and
/// `/step` last (a reader treats a step as complete once its `/step` arrives).
///
/// Dropping the writer without [`finish`](Self::finish) still closes the MCAP file, but
/// without an outcome; a crash leaves a file that [`EpisodeReader`](super::EpisodeReader)
/// reads up to the last complete chunk and [`recover`](super::recover) repairs.
pub struct EpisodeWriter<W: Write + Seek = BufWriter<File>> {
    inner: Option<mcap::Writer<W>>,
    meta: EpisodeMeta,
    channels: Channels,
    steps: u64,
    last_stamp: Option<u64>,
    flush_every: u64,
    since_flush: u64,
}

impl EpisodeWriter<BufWriter<File>> {
    /// Creates (truncates) `path` and writes the header and the opening metadata record.
    pub fn create(path: impl AsRef<Path>, meta: &EpisodeMeta) -> Result<Self> {
        Self::create_with_options(path, meta, WriterOptions::default())
    }

    /// [`create`](Self::create) with explicit options.
    pub fn create_with_options(
        path: impl AsRef<Path>,
        meta: &EpisodeMeta,
        options: WriterOptions,
    ) -> Result<Self> {
        let path = path.as_ref();
        // Validate before touching the file system.
        messages::validate_meta(meta)?;
        let file = File::create(path).map_err(|source| Error::Io {
            action: "create",
            path: path.to_owned(),
            source,
        })?;
        Self::new(BufWriter::new(file), meta, options)
    }
}

impl<W: Write + Seek> EpisodeWriter<W> {
    /// Starts an episode log on any seekable sink.
    pub fn new(sink: W, meta: &EpisodeMeta, options: WriterOptions) -> Result<Self> {
        messages::validate_meta(meta)?;
        if options.chunk_size == 0 || options.chunk_size > MAX_CHUNK_SIZE {
            return Err(Error::Limit {
                what: "chunk_size",
                value: options.chunk_size,
                max: MAX_CHUNK_SIZE,
            });
        }
        let flush_every = match options.flush_every_steps {
            Some(n) => u64::from(n.max(1)),
            None => (meta.fps.round() as u64).max(1),
        };
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.compression_level)
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size))
            .library(concat!("robottt robot-io ", env!("CARGO_PKG_VERSION")))
            .create(sink)
            .map_err(Error::McapWrite)?;
        w.write_metadata(&Metadata {
            name: META_RECORD.to_owned(),
            metadata: messages::meta_to_map(meta, None)?,
        })
        .map_err(Error::McapWrite)?;

        let no_meta = BTreeMap::new();
        let channel = |w: &mut mcap::Writer<W>, kind: Kind, topic: &str| -> Result<u16> {
            let schema = w
                .add_schema(kind.schema_name(), ENCODING, &kind.schema_data())
                .map_err(Error::McapWrite)?;
            w.add_channel(schema, topic, ENCODING, &no_meta)
                .map_err(Error::McapWrite)
        };
        let state = channel(&mut w, Kind::State, TOPIC_STATE)?;
        let mut cameras = Vec::with_capacity(meta.camera_names.len());
        for name in &meta.camera_names {
            cameras.push(channel(
                &mut w,
                Kind::Camera,
                &format!("{TOPIC_CAMERA_PREFIX}{name}"),
            )?);
        }
        let chunk = channel(&mut w, Kind::ActionChunk, TOPIC_ACTION_CHUNK)?;
        let applied = channel(&mut w, Kind::ActionApplied, TOPIC_ACTION_APPLIED)?;
        let latency = channel(&mut w, Kind::Latency, TOPIC_LATENCY)?;
        let step = channel(&mut w, Kind::Step, TOPIC_STEP)?;
        // Schemas and channels reach the disk before the first step.
        w.flush().map_err(Error::McapWrite)?;
        Ok(Self {
            inner: Some(w),
            meta: meta.clone(),
            channels: Channels {
                state,
                cameras,
                chunk,
                applied,
                step,
                latency,
            },
            steps: 0,
            last_stamp: None,
            flush_every,
            since_flush: 0,
        })
    }

    /// The episode's metadata.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// Steps written so far.
    pub fn steps_written(&self) -> u64 {
        self.steps
    }

    fn check(&self, s: &StepRecord<'_>) -> Result<()> {
        let m = &self.meta;
        let bad = |msg: String| Err(Error::InvalidInput(format!("step {}: {msg}", self.steps)));
        if let Some(last) = self.last_stamp
            && s.stamp_ns < last
        {
            return bad(format!(
                "stamp_ns {} is before the previous step's {last}",
                s.stamp_ns
            ));
        }
        if s.state.len() != m.state_dim as usize {
            return bad(format!(
                "state has {} values, state_dim is {}",
                s.state.len(),
                m.state_dim
            ));
        }
        if s.images.len() != m.camera_names.len() {
            return bad(format!(
                "{} images for {} cameras",
                s.images.len(),
                m.camera_names.len()
            ));
        }
        for (img, name) in s.images.iter().zip(&m.camera_names) {
            if (img.width, img.height) != (m.image_width, m.image_height) {
                return bad(format!(
                    "camera {name:?} is {}x{}, the episode's cameras are {}x{}",
                    img.width, img.height, m.image_width, m.image_height
                ));
            }
            let want = img.width as usize * img.height as usize * 3;
            if img.rgb.len() != want {
                return bad(format!(
                    "camera {name:?} has {} bytes, rgb8 needs {want}",
                    img.rgb.len()
                ));
            }
        }
        if let Some(c) = s.action_chunk {
            let want = m.action_horizon as usize * m.action_dim as usize;
            if m.action_horizon == 0 {
                return bad("an action chunk was given but action_horizon is 0".into());
            }
            if c.len() != want {
                return bad(format!(
                    "action chunk has {} values, expected {} x {}",
                    c.len(),
                    m.action_horizon,
                    m.action_dim
                ));
            }
        }
        if let Some(a) = s.action_applied
            && a.len() != m.action_dim as usize
        {
            return bad(format!(
                "applied action has {} values, action_dim is {}",
                a.len(),
                m.action_dim
            ));
        }
        if self.steps > u64::from(u32::MAX) {
            return bad("more than 2^32 steps in one episode".into());
        }
        Ok(())
    }

    /// Appends one control step. Checks every length against the metadata first, so a
    /// rejected step writes nothing.
    pub fn write_step(&mut self, s: &StepRecord<'_>) -> Result<()> {
        if self.inner.is_none() {
            return Err(Error::WriterClosed);
        }
        self.check(s)?;
        let r = self.write_checked(s);
        if r.is_err() {
            // A half-written step cannot be undone: refuse further writes.
            self.inner = None;
        }
        r
    }

    fn write_checked(&mut self, s: &StepRecord<'_>) -> Result<()> {
        let Some(w) = self.inner.as_mut() else {
            return Err(Error::WriterClosed);
        };
        let seq = self.steps as u32;
        let header = |channel_id: u16| MessageHeader {
            channel_id,
            sequence: seq,
            log_time: s.stamp_ns,
            publish_time: s.stamp_ns,
        };
        let c = &self.channels;
        let mut put = |id: u16, data: &[u8]| {
            w.write_to_known_channel(&header(id), data)
                .map_err(Error::McapWrite)
        };
        put(c.state, &messages::encode_joint_vector(s.state))?;
        for ((img, id), name) in s.images.iter().zip(&c.cameras).zip(&self.meta.camera_names) {
            put(
                *id,
                &messages::encode_image(s.stamp_ns, name, img.width, img.height, img.rgb),
            )?;
        }
        if let Some(chunk) = s.action_chunk {
            put(
                c.chunk,
                &messages::encode_chunk(self.meta.action_horizon, self.meta.action_dim, chunk),
            )?;
        }
        if let Some(a) = s.action_applied {
            put(c.applied, &messages::encode_joint_vector(a))?;
        }
        if let Some(ns) = s.latency_ns {
            put(c.latency, &messages::encode_latency(ns))?;
        }
        put(
            c.step,
            &messages::encode_step(&StepMsg {
                index: self.steps,
                flags: s.flags,
                source: s.source,
                stage: s.stage,
            }),
        )?;
        self.steps += 1;
        self.last_stamp = Some(s.stamp_ns);
        self.since_flush += 1;
        if self.since_flush >= self.flush_every {
            w.flush().map_err(Error::McapWrite)?;
            self.since_flush = 0;
        }
        Ok(())
    }

    /// Closes the current chunk and flushes the sink: everything written so far survives
    /// a crash of this process.
    pub fn flush(&mut self) -> Result<()> {
        let w = self.inner.as_mut().ok_or(Error::WriterClosed)?;
        w.flush().map_err(Error::McapWrite)?;
        self.since_flush = 0;
        Ok(())
    }

    /// Writes the closing `robottt.episode` record (with `outcome` and the step count),
    /// the summary and the end magic, and flushes. Returns the number of steps written.
    /// Later calls fail with [`Error::WriterClosed`].
    pub fn finish(&mut self, outcome: &Outcome) -> Result<u64> {
        let mut w = self.inner.take().ok_or(Error::WriterClosed)?;
        w.write_metadata(&Metadata {
            name: META_RECORD.to_owned(),
            metadata: messages::meta_to_map(&self.meta, Some((outcome, self.steps)))?,
        })
        .map_err(Error::McapWrite)?;
        w.finish().map_err(Error::McapWrite)?;
        let mut sink = w.into_inner();
        sink.flush().map_err(|e| Error::McapWrite(e.into()))?;
        Ok(self.steps)
    }
}
