//! `mcap` and `recover`: the episode-log reader (`EpisodeReader` over bytes in memory)
//! and `recover` (file to file, then the output read back), docs/episode-log.md.
//!
//! Seeds are logs written by robot-io's own writer (zstd chunks, finished or not, cut
//! off), and the same episode rewritten with uncompressed chunks and without chunks, so
//! that mutations inside chunks are seen by the decoder. Structure-aware: records are
//! dropped, duplicated, swapped; metadata values, message headers and bodies, channel
//! topics and chunk headers are changed with every length recomputed; CRCs are zeroed
//! (0 means "not checked" in MCAP) so a mutated chunk reaches the record parser.

use std::cell::RefCell;
use std::collections::HashMap;
use std::io::{Cursor, Seek, SeekFrom, Write};
use std::path::PathBuf;
use std::rc::Rc;

use mcap::records::{MessageHeader, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader};
use robot_io::Error as IoError;
use robot_io::log::{
    EpisodeMeta, EpisodeReader, EpisodeWriter, ImageRef, Outcome as EpisodeOutcome, Source,
    StepFlags, StepRecord, WriterOptions, read_episode, recover,
};

use crate::engine::{Outcome, Target};
use crate::error::Error;
use crate::micro;
use crate::mutate::{Field, Kind, Rng, Walker, special_f32};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_METADATA: u8 = 0x0C;
const OP_DATA_END: u8 = 0x0F;

// ---- seeds -------------------------------------------------------------------------------

fn meta(cams: &[&str], w: u32, h: u32, horizon: u32) -> EpisodeMeta {
    EpisodeMeta {
        robot: "yam-bimanual".into(),
        task: "reach-cued".into(),
        instruction: "touch the cue".into(),
        seed: 7,
        fps: 30.0,
        camera_names: cams.iter().map(|s| (*s).to_owned()).collect(),
        image_height: h,
        image_width: w,
        state_dim: 3,
        action_dim: 2,
        action_horizon: horizon,
        continues: None,
    }
}

/// A seekable sink whose bytes outlive the writer that owns it.
#[derive(Debug, Clone, Default)]
struct SharedBuf {
    bytes: Rc<RefCell<Vec<u8>>>,
    pos: u64,
}

impl Write for SharedBuf {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        let mut b = self.bytes.borrow_mut();
        let at = self.pos as usize;
        let end = at + data.len();
        if b.len() < end {
            b.resize(end, 0);
        }
        b[at..end].copy_from_slice(data);
        self.pos = end as u64;
        Ok(data.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for SharedBuf {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        let len = self.bytes.borrow().len() as i128;
        let p = match to {
            SeekFrom::Start(p) => i128::from(p),
            SeekFrom::End(d) => len + i128::from(d),
            SeekFrom::Current(d) => i128::from(self.pos) + i128::from(d),
        };
        self.pos = u64::try_from(p).map_err(|_| std::io::Error::other("seek before start"))?;
        Ok(self.pos)
    }
}

/// An episode of `steps` steps written by robot-io's writer, finished with an outcome
/// when `finish` (else dropped: closed without one).
fn episode(m: &EpisodeMeta, steps: u64, finish: bool) -> robot_io::Result<Vec<u8>> {
    let opts = WriterOptions {
        flush_every_steps: Some(2),
        ..WriterOptions::default()
    };
    let sink = SharedBuf::default();
    let bytes = Rc::clone(&sink.bytes);
    let mut w = EpisodeWriter::new(sink, m, opts)?;
    let pixels = (m.image_width * m.image_height * 3) as usize;
    for t in 0..steps {
        let rgb: Vec<Vec<u8>> = (0..m.camera_names.len())
            .map(|c| (0..pixels).map(|i| (i + c + t as usize) as u8).collect())
            .collect();
        let images: Vec<ImageRef<'_>> = rgb
            .iter()
            .map(|p| ImageRef {
                width: m.image_width,
                height: m.image_height,
                rgb: p,
            })
            .collect();
        let state = [0.1 * t as f32, -0.5, 1.0];
        let chunk: Vec<f32> = (0..m.action_horizon * m.action_dim)
            .map(|i| i as f32 * 0.01)
            .collect();
        let applied = [0.2, -0.2];
        w.write_step(&StepRecord {
            stamp_ns: 1_000_000 + t * 33_000_000,
            state: &state,
            images: &images,
            action_chunk: (m.action_horizon > 0).then_some(chunk.as_slice()),
            action_applied: (t % 3 != 2).then_some(&applied[..]),
            flags: StepFlags {
                is_first: t == 0,
                context_only: t == 4,
                supervise: t % 2 == 0,
            },
            source: Source::ALL[(t % 4) as usize],
            stage: t as i32 - 1,
            latency_ns: (t % 2 == 1).then_some(1000 + t),
        })?;
    }
    if finish {
        w.finish(&EpisodeOutcome {
            success: Some(true),
            stages_completed: 2,
        })?;
    }
    drop(w);
    Ok(bytes.take())
}

/// `input`'s records rewritten by the MCAP writer with `opts` (uncompressed chunks, or
/// no chunks): every record of the episode in its order, ids renumbered.
fn rewrite(input: &[u8], opts: mcap::WriteOptions) -> Result<Vec<u8>, mcap::McapError> {
    let sink = SharedBuf::default();
    let bytes = Rc::clone(&sink.bytes);
    let mut w = opts.create(sink)?;
    let mut schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut r = LinearReader::new();
    let mut src = input;
    while let Some(ev) = r.next_event() {
        match ev? {
            LinearReadEvent::ReadRequest(n) => {
                let k = n.min(src.len());
                r.insert(k).copy_from_slice(&src[..k]);
                r.notify_read(k);
                src = &src[k..];
            }
            LinearReadEvent::Record { opcode, data } => match mcap::parse_record(opcode, data)? {
                Record::Metadata(m) => w.write_metadata(&m)?,
                Record::Schema { header, data } => {
                    let id = w.add_schema(&header.name, &header.encoding, &data)?;
                    schemas.insert(header.id, id);
                }
                Record::Channel(c) => {
                    let schema = schemas.get(&c.schema_id).copied().unwrap_or(0);
                    let id = w.add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)?;
                    channels.insert(c.id, id);
                }
                Record::Message { header, data } => {
                    let h = MessageHeader {
                        channel_id: channels.get(&header.channel_id).copied().unwrap_or(0),
                        ..header
                    };
                    w.write_to_known_channel(&h, &data)?;
                }
                _ => {}
            },
        }
    }
    w.finish()?;
    drop(w);
    Ok(bytes.take())
}

/// The seed logs (see the module docs).
fn seeds() -> crate::error::Result<Vec<Vec<u8>>> {
    let e = |r: robot_io::Error| Error::seed("mcap", r);
    let whole = episode(&meta(&["cam0"], 4, 3, 2), 6, true).map_err(e)?;
    let open = episode(&meta(&["cam0", "wrist"], 2, 2, 0), 3, false).map_err(e)?;
    let cut = whole[..whole.len() * 3 / 5].to_vec();
    let m = |r: mcap::McapError| Error::seed("mcap", r);
    let plain = rewrite(
        &whole,
        mcap::WriteOptions::new()
            .compression(None)
            .chunk_size(Some(600)),
    )
    .map_err(m)?;
    let flat = rewrite(&whole, mcap::WriteOptions::new().use_chunks(false)).map_err(m)?;
    let plain_cut = plain[..plain.len() / 2].to_vec();
    Ok(vec![whole, open, cut, plain, flat, plain_cut])
}

// ---- the record model --------------------------------------------------------------------

/// One record: opcode and body.
#[derive(Debug, Clone)]
struct Rec {
    op: u8,
    body: Vec<u8>,
}

/// The body of the record whose 9-byte head (opcode, length) starts at `pos`.
fn body_at(bytes: &[u8], pos: usize) -> Option<(u8, &[u8])> {
    let head = bytes.get(pos..pos.checked_add(9)?)?;
    let n = usize::try_from(u64::from_le_bytes(head[1..9].try_into().ok()?)).ok()?;
    let body = bytes.get(pos + 9..(pos + 9).checked_add(n)?)?;
    Some((head[0], body))
}

/// Records framed as opcode u8, length u64, body, from `bytes[pos..]`; the rest (a cut
/// record, the end magic) is returned as the tail.
fn split(bytes: &[u8], mut pos: usize) -> (Vec<Rec>, Vec<u8>) {
    let mut v = Vec::new();
    while let Some((op, body)) = body_at(bytes, pos) {
        v.push(Rec {
            op,
            body: body.to_vec(),
        });
        pos += 9 + body.len();
        if op == OP_FOOTER {
            break;
        }
    }
    (v, bytes[pos.min(bytes.len())..].to_vec())
}

fn join(recs: &[Rec], out: &mut Vec<u8>) {
    for r in recs {
        out.push(r.op);
        out.extend_from_slice(&(r.body.len() as u64).to_le_bytes());
        out.extend_from_slice(&r.body);
    }
}

/// A chunk body: header fields, compression, and the records when uncompressed.
struct Chunk {
    head: [u8; 24],
    crc: u32,
    compression: Vec<u8>,
    records: Vec<u8>,
}

fn parse_chunk(body: &[u8]) -> Option<Chunk> {
    let mut w = Walker::new(body, 0);
    w.region(24, Kind::Bytes)?;
    let crc = w.int(4)? as u32;
    let compression = w.string()?.to_vec();
    let n = usize::try_from(w.int(8)?).ok()?;
    let records = w.region(n, Kind::Bytes)?.to_vec();
    Some(Chunk {
        head: body[..24].try_into().ok()?,
        crc,
        compression,
        records,
    })
}

fn chunk_body(c: &Chunk, fix_size: bool) -> Vec<u8> {
    let mut b = c.head.to_vec();
    if fix_size {
        b[16..24].copy_from_slice(&(c.records.len() as u64).to_le_bytes());
    }
    b.extend_from_slice(&c.crc.to_le_bytes());
    put_str(&mut b, &c.compression);
    b.extend_from_slice(&(c.records.len() as u64).to_le_bytes());
    b.extend_from_slice(&c.records);
    b
}

/// The fields of one record body; `None` where it stops parsing.
fn body_fields(
    op: u8,
    body: &[u8],
    w: &mut Walker<'_>,
    nested: &mut Vec<(usize, usize)>,
) -> Option<()> {
    match op {
        OP_MESSAGE => {
            w.int(2)?;
            w.int(4)?;
            w.int(8)?;
            w.int(8)?;
            w.region(body.len().checked_sub(w.pos)?, Kind::Floats)?;
        }
        OP_CHUNK => {
            w.int(8)?;
            w.int(8)?;
            w.int(8)?;
            w.int(4)?;
            let comp = w.string()?;
            let n = usize::try_from(w.int(8)?).ok()?;
            let at = w.pos;
            w.region(n, Kind::Bytes)?;
            if comp.is_empty() {
                nested.push((at, n));
            }
        }
        OP_METADATA => {
            w.string()?;
            w.int(4)?;
            while w.pos < body.len() {
                w.string()?;
                w.string()?;
            }
        }
        OP_CHANNEL => {
            w.int(2)?;
            w.int(2)?;
            w.string()?;
            w.string()?;
            w.int(4)?;
        }
        OP_SCHEMA => {
            w.int(2)?;
            w.string()?;
            w.string()?;
            let n = usize::try_from(w.int(4)?).ok()?;
            w.region(n, Kind::Bytes)?;
        }
        OP_FOOTER => {
            w.int(8)?;
            w.int(8)?;
            w.int(4)?;
        }
        OP_DATA_END => {
            w.int(4)?;
        }
        _ => {
            w.region(body.len(), Kind::Bytes)?;
        }
    }
    Some(())
}

/// Fields of the records in `bytes` (at file offset `base`), into chunks that are not
/// compressed.
fn walk(bytes: &[u8], base: usize, out: &mut Vec<Field>) {
    let mut pos = 0;
    while let Some((op, body)) = body_at(bytes, pos) {
        out.push(Field::new(base + pos, 1, Kind::Int));
        out.push(Field::new(base + pos + 1, 8, Kind::Int));
        let at = base + pos + 9;
        let mut w = Walker::new(body, 0);
        let mut nested = Vec::new();
        let _ = body_fields(op, body, &mut w, &mut nested);
        out.extend(
            w.fields
                .iter()
                .map(|f| Field::new(f.offset + at, f.len, f.kind)),
        );
        for (s, n) in nested {
            walk(&body[s..s + n], at + s, out);
        }
        pos += 9 + body.len();
    }
}

fn fields(input: &[u8]) -> Vec<Field> {
    let mut out = vec![Field::new(0, 8.min(input.len()), Kind::Bytes)];
    if input.len() > 8 {
        walk(&input[8..], 8, &mut out);
    }
    out
}

// ---- structured mutations ----------------------------------------------------------------

/// Values at the edges of what a metadata key may hold.
fn meta_value(rng: &mut Rng) -> String {
    if rng.chance(1, 30) {
        return "x".repeat(70_000);
    }
    let v = *rng.pick(&[
        "",
        "0",
        "1",
        "2",
        "-1",
        "16",
        "17",
        "256",
        "257",
        "1024",
        "1025",
        "4096",
        "4097",
        "4294967295",
        "4294967296",
        "18446744073709551615",
        "1e309",
        "NaN",
        "inf",
        "0.0",
        "-0",
        "true",
        "false",
        "unknown",
        "[]",
        "[\"cam0\"]",
        "[\"cam0\",\"cam0\"]",
        "[\"a/b\"]",
        "[\"cam0\",\"wrist\",\"top\"]",
        "[1]",
        "{}",
    ]);
    v.to_owned()
}

fn put_str(out: &mut Vec<u8>, s: &[u8]) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s);
}

/// A metadata record with one value, key or the name changed.
fn mutate_metadata(body: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
    let mut w = Walker::new(body, 0);
    let mut name = w.string()?.to_vec();
    w.int(4)?;
    let mut map: Vec<(Vec<u8>, Vec<u8>)> = Vec::new();
    while w.pos < body.len() {
        let k = w.string()?.to_vec();
        let v = w.string()?.to_vec();
        map.push((k, v));
    }
    match rng.below(8) {
        0 => name = b"robottt.other".to_vec(),
        1 if !map.is_empty() => {
            let i = rng.below(map.len());
            map.remove(i);
        }
        2 => map.push((b"complete".to_vec(), meta_value(rng).into_bytes())),
        _ if !map.is_empty() => {
            let i = rng.below(map.len());
            map[i].1 = meta_value(rng).into_bytes();
        }
        _ => {}
    }
    let mut m = Vec::new();
    for (k, v) in &map {
        put_str(&mut m, k);
        put_str(&mut m, v);
    }
    let mut out = Vec::new();
    put_str(&mut out, &name);
    out.extend_from_slice(&(m.len() as u32).to_le_bytes());
    out.extend_from_slice(&m);
    Some(out)
}

/// A message with its header (channel, sequence, time) or body changed; the body starts
/// at byte 22.
fn mutate_message(body: &mut Vec<u8>, rng: &mut Rng) {
    if body.len() < 22 {
        return;
    }
    match rng.below(8) {
        0 => {
            let s = u32::from_le_bytes(body[2..6].try_into().unwrap_or([0; 4]));
            let s = *rng.pick(&[s.wrapping_add(1), s.wrapping_sub(1), 0, u32::MAX]);
            body[2..6].copy_from_slice(&s.to_le_bytes());
        }
        1 => {
            let t = u64::from_le_bytes(body[6..14].try_into().unwrap_or([0; 8]));
            let t = *rng.pick(&[t.wrapping_add(1), t.wrapping_sub(66_000_000), 0, u64::MAX]);
            body[6..14].copy_from_slice(&t.to_le_bytes());
        }
        2 => {
            let c = (rng.below(12) as u16).to_le_bytes();
            body[0..2].copy_from_slice(&c);
        }
        3 | 4 if body.len() >= 26 => {
            let n = (body.len() - 22) / 4;
            let at = 22 + 4 * rng.below(n);
            body[at..at + 4].copy_from_slice(&special_f32(rng).to_le_bytes());
        }
        5 => {
            let at = 22 + rng.below(body.len() - 21);
            body.truncate(at);
        }
        6 => {
            // A protobuf varint made long or huge, a length made huge, a stray key.
            let at = 22 + rng.below(body.len() - 21);
            let junk: [&[u8]; 4] = [
                &[0xff; 11],
                &[0x80, 0x80, 0x80, 0x80, 0x10],
                &[0x0a, 0xff, 0xff, 0xff, 0xff, 0x0f],
                &[0x35],
            ];
            let j = *rng.pick(&junk);
            body.splice(at..at, j.iter().copied());
        }
        _ if body.len() > 22 => {
            let at = 22 + rng.below(body.len() - 22);
            body[at] ^= 1 << rng.below(8);
        }
        _ => {}
    }
}

/// A channel with its topic or schema changed.
fn mutate_channel(body: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
    let mut w = Walker::new(body, 0);
    w.int(2)?;
    let schema = w.int(2)? as u16;
    w.string()?;
    let rest = &body[w.pos..];
    let topic = *rng.pick(&[
        "/observation/state",
        "/camera/cam0",
        "/camera/wrist",
        "/camera/other",
        "/step",
        "/action/chunk",
        "/action/applied",
        "/policy/latency",
        "/unknown",
    ]);
    let schema = if rng.chance(1, 3) {
        rng.below(12) as u16
    } else {
        schema
    };
    let mut out = body[..2].to_vec();
    out.extend_from_slice(&schema.to_le_bytes());
    put_str(&mut out, topic.as_bytes());
    out.extend_from_slice(rest);
    Some(out)
}

/// One list-level (drop, duplicate, swap) or record-level change of `recs`.
fn mutate_list(recs: &mut Vec<Rec>, rng: &mut Rng) {
    if recs.is_empty() {
        return;
    }
    let i = rng.below(recs.len());
    match rng.below(10) {
        0 => {
            recs.remove(i);
        }
        1 => {
            let r = recs[i].clone();
            recs.insert(i, r);
        }
        2 if i + 1 < recs.len() => recs.swap(i, i + 1),
        _ => {
            let r = &mut recs[i];
            let changed = match r.op {
                OP_METADATA => mutate_metadata(&r.body, rng),
                OP_CHANNEL => mutate_channel(&r.body, rng),
                OP_MESSAGE => {
                    mutate_message(&mut r.body, rng);
                    None
                }
                OP_CHUNK => {
                    mutate_chunk(&mut r.body, rng);
                    None
                }
                _ => {
                    if !r.body.is_empty() {
                        let at = rng.below(r.body.len());
                        r.body[at] ^= 1 << rng.below(8);
                    }
                    None
                }
            };
            if let Some(b) = changed {
                r.body = b;
            }
        }
    }
}

/// Every message of one step moved together: its time set back (or far ahead), or its
/// sequence number changed, so the step stays consistent in itself and only its place in
/// the episode is wrong.
fn retime_step(recs: &mut [Rec], rng: &mut Rng) {
    let seqs: Vec<u32> = recs
        .iter()
        .filter(|r| r.op == OP_MESSAGE && r.body.len() >= 22)
        .map(|r| u32::from_le_bytes(r.body[2..6].try_into().unwrap_or([0; 4])))
        .collect();
    if seqs.is_empty() {
        return;
    }
    let seq = *rng.pick(&seqs);
    let time = *rng.pick(&[0u64, 1, 1_000_000, u64::MAX]);
    let renumber = rng.chance(1, 3);
    let new_seq = seq.wrapping_add(*rng.pick(&[1u32, 2, u32::MAX]));
    for r in recs
        .iter_mut()
        .filter(|r| r.op == OP_MESSAGE && r.body.len() >= 22)
    {
        if r.body[2..6] == seq.to_le_bytes() {
            if renumber {
                r.body[2..6].copy_from_slice(&new_seq.to_le_bytes());
            } else {
                r.body[6..14].copy_from_slice(&time.to_le_bytes());
                r.body[14..22].copy_from_slice(&time.to_le_bytes());
            }
        }
    }
}

/// A chunk with its inner records changed (when uncompressed) or its header changed.
fn mutate_chunk(body: &mut Vec<u8>, rng: &mut Rng) {
    let Some(mut c) = parse_chunk(body) else {
        return;
    };
    if c.compression.is_empty() && rng.chance(4, 5) {
        let (mut inner, tail) = split(&c.records, 0);
        if rng.chance(1, 4) {
            retime_step(&mut inner, rng);
        } else {
            mutate_list(&mut inner, rng);
        }
        let mut recs = Vec::new();
        join(&inner, &mut recs);
        recs.extend_from_slice(&tail);
        c.records = recs;
        c.crc = 0;
        *body = chunk_body(&c, rng.chance(7, 8));
        return;
    }
    match rng.below(3) {
        0 => {
            let huge = *rng.pick(&[0u64, 1, 1 << 28, (1 << 28) + 1, 1 << 40, u64::MAX]);
            c.head[16..24].copy_from_slice(&huge.to_le_bytes());
        }
        1 => c.compression = (*rng.pick(&[&b"lz4"[..], b"zstd", b"", b"xz"])).to_vec(),
        _ => c.crc = rng.next_u64() as u32,
    }
    *body = chunk_body(&c, false);
}

fn mutate_structured(input: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
    if !input.starts_with(MAGIC) {
        return None;
    }
    let (mut recs, tail) = split(input, 8);
    if rng.chance(1, 8) {
        retime_step(&mut recs, rng);
    }
    for _ in 0..1 + rng.below(2) {
        mutate_list(&mut recs, rng);
    }
    let mut out = MAGIC.to_vec();
    join(&recs, &mut out);
    out.extend_from_slice(&tail);
    Some(out)
}

/// Zeroes the CRCs of chunks, the data end and the footer (0: not checked), in place.
fn zero_crcs(input: &mut [u8]) {
    let mut pos = 8;
    while let Some((op, body)) = body_at(input, pos) {
        let (at, end) = (pos + 9, pos + 9 + body.len());
        let crc_at = match op {
            OP_CHUNK => Some(at + 24),
            OP_DATA_END => Some(at),
            OP_FOOTER => Some(at + 16),
            _ => None,
        };
        if let Some(c) = crc_at.filter(|c| c + 4 <= end) {
            input[c..c + 4].fill(0);
        }
        pos = end;
    }
}

// ---- the targets -------------------------------------------------------------------------

/// The episode-log reader target.
#[derive(Debug, Default)]
pub struct Reader;

impl Reader {
    /// The target.
    pub fn new() -> Self {
        Self
    }
}

fn open_outcome(e: &IoError) -> Outcome {
    match e {
        IoError::NotAnEpisodeLog(s) => Outcome::at("1 not an episode log", s.clone()),
        IoError::UnsupportedVersion { .. } | IoError::Metadata(_) | IoError::Limit { .. } => {
            Outcome::at("2 metadata refused", e.to_string())
        }
        other => Outcome::at("2 metadata refused", other.to_string())
            .violated(format!("open failed with an unexpected error: {other}")),
    }
}

/// A step's lengths against the metadata (the reader's promise).
fn check_step(m: &EpisodeMeta, s: &robot_io::log::Step) -> Option<String> {
    let img = m.camera_names.len() * m.image_width as usize * m.image_height as usize * 3;
    let chunk = m.action_horizon as usize * m.action_dim as usize;
    let bad = s.state.len() != m.state_dim as usize
        || s.images.len() != img
        || s.action_chunk.as_ref().is_some_and(|c| c.len() != chunk)
        || s.action_applied
            .as_ref()
            .is_some_and(|a| a.len() != m.action_dim as usize);
    bad.then(|| format!("step {} does not have the metadata's lengths", s.index))
}

impl Target for Reader {
    fn name(&self) -> &'static str {
        "mcap"
    }

    fn seeds(&mut self) -> crate::error::Result<Vec<Vec<u8>>> {
        seeds()
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        fields(input)
    }

    fn mutate_structured(&self, input: &[u8], _c: &[Vec<u8>], rng: &mut Rng) -> Option<Vec<u8>> {
        mutate_structured(input, rng)
    }

    fn fixup(&self, input: &mut Vec<u8>, _rng: &mut Rng) {
        zero_crcs(input);
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        let mut r = match EpisodeReader::new(Cursor::new(input)) {
            Ok(r) => r,
            Err(e) => return open_outcome(&e),
        };
        let m = r.meta().clone();
        let mut steps = 0u64;
        loop {
            match r.next_step() {
                Ok(Some(s)) => {
                    steps += 1;
                    if let Some(v) = check_step(&m, &s) {
                        return Outcome::at("4 corrupt after a step", "").violated(v);
                    }
                }
                Ok(None) => break,
                Err(IoError::Corrupt { steps_read, reason }) => {
                    let depth = if steps_read == 0 {
                        "3 corrupt before a step"
                    } else {
                        "4 corrupt after a step"
                    };
                    return Outcome::at(depth, reason);
                }
                Err(e) => {
                    return Outcome::at("4 corrupt after a step", e.to_string()).violated(format!(
                        "next_step failed with an error other than Corrupt: {e}"
                    ));
                }
            }
        }
        match r.truncation() {
            Some(t) => Outcome::at("5 truncated", t.reason.clone()),
            None => Outcome::at("6 whole", if steps == 0 { "no steps" } else { "" }),
        }
    }
}

/// The `recover` target: input file, recovered file, read back.
#[derive(Debug)]
pub struct Recover {
    input: PathBuf,
    output: PathBuf,
    _dir: micro::Scratch,
}

impl Recover {
    /// The target, with its scratch files.
    pub fn new() -> crate::error::Result<Self> {
        let d = micro::Scratch::new("recover")?;
        Ok(Self {
            input: d.file("in.mcap"),
            output: d.file("out.mcap"),
            _dir: d,
        })
    }
}

impl Target for Recover {
    fn name(&self) -> &'static str {
        "recover"
    }

    fn seeds(&mut self) -> crate::error::Result<Vec<Vec<u8>>> {
        seeds()
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        fields(input)
    }

    fn mutate_structured(&self, input: &[u8], _c: &[Vec<u8>], rng: &mut Rng) -> Option<Vec<u8>> {
        mutate_structured(input, rng)
    }

    fn fixup(&self, input: &mut Vec<u8>, _rng: &mut Rng) {
        zero_crcs(input);
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        if let Err(e) = std::fs::write(&self.input, input) {
            return Outcome::at("0 scratch file not written", e.to_string())
                .violated(format!("scratch file: {e}"));
        }
        let _ = std::fs::remove_file(&self.output);
        let rep = match recover(&self.input, &self.output) {
            Ok(rep) => rep,
            Err(e) => {
                let o = open_outcome(&e);
                return if o.violation.is_some() {
                    Outcome::at("3 recover failed", e.to_string())
                        .violated(format!("recover failed past the metadata: {e}"))
                } else {
                    o
                };
            }
        };
        let depth = if rep.problem.is_some() {
            "4 recovered, damage cut"
        } else {
            "5 recovered whole"
        };
        let out = Outcome::at(depth, rep.problem.clone().unwrap_or_default());
        match read_episode(&self.output) {
            Ok(d) if d.truncation.is_none() && d.len as u64 == rep.steps && d.outcome.is_some() => {
                out
            }
            Ok(d) => out.violated(format!(
                "the recovered log is not whole: {} steps of {}, truncation {:?}, outcome {:?}",
                d.len, rep.steps, d.truncation, d.outcome
            )),
            Err(e) => out.violated(format!("the recovered log does not read: {e}")),
        }
    }
}
