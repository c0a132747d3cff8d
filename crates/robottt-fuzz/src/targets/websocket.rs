//! `websocket`: the openpi endpoint's own websocket framing (`robottt_serve::openpi::ws`,
//! RFC 6455 §5 server side) reading a client's byte stream: headers of every length form,
//! masks, fragments, interleaved pings and closes, and reads that split the stream
//! anywhere. The input's first byte is the most bytes one socket read returns (0: no
//! limit); the rest is what the client sent.
//!
//! Checked on every case: no message is longer than the limit; what the reader wrote back
//! (pongs, the close's echo) is a run of well-formed unmasked server frames; and, read by
//! tungstenite's server-side reader as well, every message both readers return at the
//! same position has the same bytes (a differential oracle).

use robottt_serve::openpi::ws::{Conn, Message, Scripted, WsError, client_frame};
use tungstenite::protocol::{Role, WebSocket, WebSocketConfig};

use crate::engine::{Outcome, Target};
use crate::error::Result;
use crate::mutate::{Field, Kind, Rng};

/// The reader's message limit, bytes.
const MAX: usize = 4096;
/// Most messages read from one input.
const MAX_MESSAGES: usize = 64;
const MASK: [u8; 4] = [0x9c, 0x01, 0x5e, 0xa7];

/// The websocket target (stateless: every case is a new connection).
#[derive(Debug, Default)]
pub struct Websocket;

/// A frame's header as found in a stream: (offset, header length, payload length).
fn frames(stream: &[u8]) -> Vec<(usize, usize, usize)> {
    let mut out = Vec::new();
    let mut at = 0;
    while at + 2 <= stream.len() {
        let b1 = stream[at + 1];
        let ext = match b1 & 0x7F {
            126 => 2,
            127 => 8,
            _ => 0,
        };
        let head = 2 + ext + if b1 & 0x80 != 0 { 4 } else { 0 };
        if at + head > stream.len() {
            break;
        }
        let len = match ext {
            0 => usize::from(b1 & 0x7F),
            2 => usize::from(u16::from_be_bytes([stream[at + 2], stream[at + 3]])),
            _ => {
                let mut b = [0u8; 8];
                b.copy_from_slice(&stream[at + 2..at + 10]);
                usize::try_from(u64::from_be_bytes(b)).unwrap_or(usize::MAX)
            }
        };
        out.push((at, head, len));
        match at.checked_add(head).and_then(|a| a.checked_add(len)) {
            Some(next) if next <= stream.len() => at = next,
            _ => break,
        }
    }
    out
}

/// Whether `w` is a run of final, unmasked pong and close frames that fills it exactly.
fn well_formed_replies(w: &[u8]) -> bool {
    let mut at = 0;
    while at < w.len() {
        if at + 2 > w.len() {
            return false;
        }
        let (b0, b1) = (w[at], w[at + 1]);
        if !matches!(b0, 0x8A | 0x88) || b1 & 0x80 != 0 || usize::from(b1) > 125 {
            return false;
        }
        at += 2 + usize::from(b1);
    }
    at == w.len()
}

/// The data messages tungstenite's server-side reader returns, up to its first error.
fn oracle(stream: &[u8], chunk: usize) -> Vec<Vec<u8>> {
    let s = Scripted {
        input: stream.to_vec(),
        chunk,
        ..Scripted::default()
    };
    let cfg = WebSocketConfig::default()
        .max_message_size(Some(MAX))
        .max_frame_size(Some(MAX));
    let mut ws = WebSocket::from_raw_socket(s, Role::Server, Some(cfg));
    let mut out = Vec::new();
    while out.len() < MAX_MESSAGES {
        match ws.read() {
            Ok(tungstenite::Message::Binary(b)) => out.push(b.to_vec()),
            Ok(tungstenite::Message::Text(t)) => out.push(t.as_bytes().to_vec()),
            Ok(tungstenite::Message::Close(_)) | Err(_) => break,
            Ok(_) => {}
        }
    }
    out
}

impl Target for Websocket {
    fn name(&self) -> &'static str {
        "websocket"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        let obs: Vec<u8> = (0..2000u32).map(|i| (i * 7) as u8).collect();
        let mut a = vec![0u8];
        a.extend(client_frame(0x82, b"hello", MASK));
        a.extend(client_frame(0x82, &obs[..300], MASK));
        a.extend(client_frame(0x88, &1000u16.to_be_bytes(), MASK));
        let mut b = vec![3u8];
        b.extend(client_frame(0x02, &obs[..40], MASK));
        b.extend(client_frame(0x89, b"ping", MASK));
        b.extend(client_frame(0x00, &obs[40..90], [1, 2, 3, 4]));
        b.extend(client_frame(0x80, &obs[90..91], MASK));
        b.extend(client_frame(0x81, "text é".as_bytes(), MASK));
        b.extend(client_frame(0x88, &1001u16.to_be_bytes(), MASK));
        let mut c = vec![7u8];
        c.extend(client_frame(0x82, &obs, MASK));
        c.extend(client_frame(0x8A, b"", MASK));
        c.extend(client_frame(0x82, b"", MASK));
        c.extend(client_frame(0x88, b"", MASK));
        Ok(vec![a, b, c])
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        let Some(stream) = input.get(1..) else {
            return Vec::new();
        };
        let mut out = vec![Field::new(0, 1, Kind::Int)];
        for (at, head, len) in frames(stream) {
            out.push(Field::new(1 + at, head, Kind::Bytes));
            let n = len.min(stream.len() - at - head);
            if n > 0 {
                out.push(Field::new(1 + at + head, n, Kind::Bytes));
            }
        }
        out
    }

    fn mutate_structured(
        &self,
        input: &[u8],
        corpus: &[Vec<u8>],
        rng: &mut Rng,
    ) -> Option<Vec<u8>> {
        let input = if rng.chance(1, 4) {
            corpus[rng.below(corpus.len().min(3))].as_slice()
        } else {
            input
        };
        let (&chunk, stream) = input.split_first()?;
        let fs = frames(stream);
        if fs.is_empty() {
            return None;
        }
        let &(at, head, len) = rng.pick(&fs);
        let end = (at + head).saturating_add(len).min(stream.len());
        let mut out = vec![chunk];
        out.extend_from_slice(&stream[..at]);
        let frame = &stream[at..end];
        match rng.below(5) {
            // Its payload again under a header of another length form or a boundary length.
            0 => {
                let n = *rng.pick(&[0usize, 125, 126, 127, 65_535, 65_536, MAX, MAX + 1]);
                let payload: Vec<u8> = frame[head.min(frame.len())..]
                    .iter()
                    .copied()
                    .cycle()
                    .take(n)
                    .collect();
                out.extend(client_frame(frame[0], &payload, MASK));
            }
            // Split into two fragments (a data frame) or two frames of its opcode.
            1 => {
                let payload = vec![0x5a; len.min(2 * MAX)];
                let cut = rng.below(payload.len() + 1);
                out.extend(client_frame(frame[0] & 0x0F, &payload[..cut], MASK));
                out.extend(client_frame(0x80, &payload[cut..], MASK));
            }
            // Another opcode, FIN or reserved bit.
            2 => {
                let mut f = frame.to_vec();
                f[0] ^= 1 << rng.below(8);
                out.extend(f);
            }
            // Twice, or cut short.
            3 => {
                out.extend_from_slice(frame);
                out.extend_from_slice(&frame[..rng.below(frame.len() + 1)]);
            }
            // A ping or close of its own in front.
            _ => {
                let op = *rng.pick(&[0x89u8, 0x8A, 0x88]);
                out.extend(client_frame(op, &[7; 2], MASK));
                out.extend_from_slice(frame);
            }
        }
        out.extend_from_slice(&stream[end..]);
        Some(out)
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        let Some((&chunk, stream)) = input.split_first() else {
            return Outcome::at("0 no message", "empty");
        };
        let chunk = usize::from(chunk);
        let s = Scripted {
            input: stream.to_vec(),
            chunk,
            ..Scripted::default()
        };
        let mut conn = Conn::new(s, &[], MAX);
        let mut ours: Vec<Vec<u8>> = Vec::new();
        let mut end = "";
        let mut closed = false;
        while ours.len() < MAX_MESSAGES {
            match conn.read() {
                Ok(Message::Binary(b) | Message::Text(b)) => ours.push(b.to_vec()),
                Ok(Message::Close(_)) => {
                    closed = true;
                    break;
                }
                Err(e) => {
                    end = match e {
                        WsError::Eof => "eof",
                        WsError::Io(_) => "cut",
                        WsError::TooLarge { .. } => "too large",
                        WsError::Protocol(why) => why,
                    };
                    break;
                }
            }
        }
        let o = match (ours.is_empty(), closed) {
            (_, true) if !ours.is_empty() => Outcome::at("2 closed by the client", ""),
            (true, _) => Outcome::at("0 no message", end),
            _ => Outcome::at("1 messages", end),
        };
        if let Some(m) = ours.iter().find(|m| m.len() > MAX) {
            return o.violated(format!(
                "a message of {} bytes over the limit {MAX}",
                m.len()
            ));
        }
        let written = conn.get_mut().written.clone();
        if !well_formed_replies(&written) {
            return o.violated("what the reader wrote back is not pong and close frames");
        }
        let theirs = oracle(stream, chunk);
        if let Some(i) = (0..ours.len().min(theirs.len())).find(|&i| ours[i] != theirs[i]) {
            return o.violated(format!("message {i} differs from tungstenite's"));
        }
        o
    }
}
