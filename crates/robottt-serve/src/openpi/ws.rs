//! The openpi endpoint's websocket framing, the server's side of RFC 6455 §5: masked client
//! frames in, unmasked frames out, no extensions, fragmented messages and interleaved
//! control frames as the RFC allows them.
//!
//! Why not tungstenite's frame layer (the upgrade is ours already, in `server.rs`): an
//! observation of three 224 × 224 images is a ~450 KB frame, and tungstenite stages every
//! read in its own buffer, zeroed before each read, then moves the bytes into the message
//! and unmasks them there; `perf` put that work, with the kernel's copy, at ~70 of the
//! ~90 µs of server CPU per request (docs/experiments/2026-12-transport.md). Here a message
//! is read straight from the socket into one buffer reused from message to message (zeroed
//! only when it grows) and unmasked 32 bytes at a time as each read lands, while it is in
//! cache: the kernel's copy is the only one.

use std::fmt;
use std::io::{self, Read, Write};

/// Largest control frame payload (RFC 6455 §5.5).
pub const MAX_CONTROL: usize = 125;
/// How much a header read may take from the socket: a header is at most 14 bytes, and the
/// rest of such a read (the start of a payload) is copied out once.
const HEAD_READ: usize = 4096;

/// A frame's opcode (RFC 6455 §5.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opcode {
    /// The next fragment of a text or binary message.
    Continuation = 0x0,
    /// UTF-8 text (the endpoint refuses it: observations are msgpack).
    Text = 0x1,
    /// Binary data: an observation.
    Binary = 0x2,
    /// Close, with an optional status code and reason.
    Close = 0x8,
    /// Ping: answered with a pong carrying its payload.
    Ping = 0x9,
    /// Pong: ignored.
    Pong = 0xA,
}

impl Opcode {
    fn from_bits(b: u8) -> Option<Self> {
        Some(match b {
            0x0 => Self::Continuation,
            0x1 => Self::Text,
            0x2 => Self::Binary,
            0x8 => Self::Close,
            0x9 => Self::Ping,
            0xA => Self::Pong,
            _ => return None,
        })
    }

    fn is_control(self) -> bool {
        (self as u8) & 0x8 != 0
    }
}

/// A whole message from the client; its bytes are borrowed until the next read.
#[derive(Debug, PartialEq, Eq)]
pub enum Message<'a> {
    /// A binary message (every fragment, unmasked).
    Binary(&'a [u8]),
    /// A text message (not checked for UTF-8: the endpoint refuses text either way).
    Text(&'a [u8]),
    /// The client's close, with its status code if it sent one; already answered.
    Close(Option<u16>),
}

/// Why a message could not be read.
#[derive(Debug)]
pub enum WsError {
    /// The client closed the socket between frames.
    Eof,
    /// The socket failed, or closed inside a frame.
    Io(io::Error),
    /// A message longer than the limit, known from a frame header before its payload was
    /// read: the socket is then mid-frame and must not be read as frames again.
    TooLarge {
        /// The message's length so far with this frame, bytes.
        len: u64,
        /// The limit, bytes.
        max: usize,
    },
    /// A frame RFC 6455 forbids from a client; close code 1002.
    Protocol(&'static str),
}

impl fmt::Display for WsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Eof => write!(f, "the client closed the connection"),
            Self::Io(e) => write!(f, "{e}"),
            Self::TooLarge { len, max } => {
                write!(
                    f,
                    "a message of at least {len} bytes, over the limit of {max}"
                )
            }
            Self::Protocol(why) => write!(f, "websocket protocol error: {why}"),
        }
    }
}

impl From<io::Error> for WsError {
    fn from(e: io::Error) -> Self {
        Self::Io(e)
    }
}

/// XORs `buf` with the 4-byte `mask`, starting at byte `phase` of it (the frame's payload
/// offset of `buf[0]`, RFC 6455 §5.3); 32 bytes at a time, which the compiler vectorizes.
pub fn unmask(buf: &mut [u8], mask: [u8; 4], phase: usize) {
    let mut m = [0u8; 32];
    for (i, b) in m.iter_mut().enumerate() {
        *b = mask[(i + phase) % 4];
    }
    let mut chunks = buf.chunks_exact_mut(32);
    for c in &mut chunks {
        for (b, k) in c.iter_mut().zip(m.iter()) {
            *b ^= *k;
        }
    }
    for (b, k) in chunks.into_remainder().iter_mut().zip(m.iter()) {
        *b ^= *k;
    }
}

/// One websocket connection, server side, over a blocking stream.
pub struct Conn<S> {
    stream: S,
    /// Bytes read past what has been parsed: `head[start..end]`.
    head: Vec<u8>,
    start: usize,
    end: usize,
    /// The message buffer; its length is the largest message so far, `len` this one's.
    msg: Vec<u8>,
    len: usize,
    max_message: usize,
    /// The frame being sent: header and payload in one write.
    out: Vec<u8>,
    close_sent: bool,
}

impl<S: Read + Write> Conn<S> {
    /// A connection whose upgrade is done; `rest`: bytes already read past the request
    /// head (a client may pipeline frames behind its upgrade); messages over
    /// `max_message` bytes are refused.
    pub fn new(stream: S, rest: &[u8], max_message: usize) -> Self {
        let mut head = vec![0; HEAD_READ.max(rest.len())];
        head[..rest.len()].copy_from_slice(rest);
        Self {
            stream,
            head,
            start: 0,
            end: rest.len(),
            msg: Vec::new(),
            len: 0,
            max_message,
            out: Vec::new(),
            close_sent: false,
        }
    }

    /// The underlying stream (for timeouts, and for draining it raw).
    pub fn get_mut(&mut self) -> &mut S {
        &mut self.stream
    }

    /// Whether this side has sent its close frame.
    pub fn close_sent(&self) -> bool {
        self.close_sent
    }

    /// Reads the next message: pings are answered and pongs dropped on the way; a close is
    /// answered with the same code and returned.
    pub fn read(&mut self) -> Result<Message<'_>, WsError> {
        self.len = 0;
        let mut kind: Option<Opcode> = None;
        loop {
            let (fin, op, len, mask) = self.frame_header(kind.is_none())?;
            if op.is_control() {
                let mut payload = [0u8; MAX_CONTROL];
                let p = &mut payload[..len];
                self.payload_into(p, mask)?;
                match op {
                    Opcode::Ping if !self.close_sent => self.send(Opcode::Pong, p)?,
                    Opcode::Close => return self.closed_by_client(p),
                    _ => {}
                }
                continue;
            }
            kind = match (kind, op) {
                (None, Opcode::Continuation) => {
                    return Err(WsError::Protocol("a continuation frame outside a message"));
                }
                (Some(_), Opcode::Text | Opcode::Binary) => {
                    return Err(WsError::Protocol(
                        "a new message before the last one's final fragment",
                    ));
                }
                (None, op) => Some(op),
                (k, _) => k,
            };
            let total = self.len as u64 + len as u64;
            if total > self.max_message as u64 {
                return Err(WsError::TooLarge {
                    len: total,
                    max: self.max_message,
                });
            }
            let (from, to) = (self.len, total as usize);
            if self.msg.len() < to {
                self.msg.resize(to, 0);
            }
            let mut buf = std::mem::take(&mut self.msg);
            let r = self.payload_into(&mut buf[from..to], mask);
            self.msg = buf;
            r?;
            self.len = to;
            if fin {
                let m = &self.msg[..self.len];
                return Ok(match kind {
                    Some(Opcode::Text) => Message::Text(m),
                    _ => Message::Binary(m),
                });
            }
        }
    }

    /// Sends one unfragmented binary message.
    pub fn send_binary(&mut self, payload: &[u8]) -> io::Result<()> {
        self.send(Opcode::Binary, payload)
    }

    /// Sends one unfragmented text message.
    pub fn send_text(&mut self, text: &str) -> io::Result<()> {
        self.send(Opcode::Text, text.as_bytes())
    }

    /// Sends a close frame with `code` and `reason` (cut to fit a control frame, at a
    /// character boundary); later closes are not sent.
    pub fn send_close(&mut self, code: u16, reason: &str) -> io::Result<()> {
        if self.close_sent {
            return Ok(());
        }
        let mut cut = reason.len().min(MAX_CONTROL - 2);
        while !reason.is_char_boundary(cut) {
            cut -= 1;
        }
        let mut p = Vec::with_capacity(2 + cut);
        p.extend_from_slice(&code.to_be_bytes());
        p.extend_from_slice(&reason.as_bytes()[..cut]);
        self.send(Opcode::Close, &p)?;
        self.close_sent = true;
        Ok(())
    }

    fn send(&mut self, op: Opcode, payload: &[u8]) -> io::Result<()> {
        self.out.clear();
        self.out.push(0x80 | op as u8);
        match payload.len() {
            n @ 0..=125 => self.out.push(n as u8),
            n @ 126..=0xFFFF => {
                self.out.push(126);
                self.out.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                self.out.push(127);
                self.out.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        self.out.extend_from_slice(payload);
        self.stream.write_all(&self.out)?;
        self.stream.flush()
    }

    fn closed_by_client(&mut self, p: &[u8]) -> Result<Message<'_>, WsError> {
        let code = match p.len() {
            0 => None,
            1 => return Err(WsError::Protocol("a close frame with a 1-byte payload")),
            _ => Some(u16::from_be_bytes([p[0], p[1]])),
        };
        // Echo the code (§5.5.1); 1000 where none was given or it may not be sent back.
        let echo =
            code.filter(|c| (1000..=4999).contains(c) && ![1004, 1005, 1006, 1015].contains(c));
        self.send_close(echo.unwrap_or(1000), "")?;
        Ok(Message::Close(code))
    }

    /// Ensures `n` unparsed header bytes; `at_start`: a clean end of stream here is
    /// [`WsError::Eof`].
    fn need(&mut self, n: usize, at_start: bool) -> Result<(), WsError> {
        if self.end - self.start >= n {
            return Ok(());
        }
        self.head.copy_within(self.start..self.end, 0);
        self.end -= self.start;
        self.start = 0;
        while self.end < n {
            let got = self.read_some_into_head()?;
            if got == 0 {
                return Err(if at_start && self.end == 0 {
                    WsError::Eof
                } else {
                    WsError::Io(io::ErrorKind::UnexpectedEof.into())
                });
            }
        }
        Ok(())
    }

    fn read_some_into_head(&mut self) -> io::Result<usize> {
        loop {
            match self.stream.read(&mut self.head[self.end..]) {
                Ok(n) => {
                    self.end += n;
                    return Ok(n);
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// Parses one frame header: (fin, opcode, payload length, mask).
    fn frame_header(&mut self, at_start: bool) -> Result<(bool, Opcode, usize, [u8; 4]), WsError> {
        self.need(2, at_start)?;
        let (b0, b1) = (self.head[self.start], self.head[self.start + 1]);
        if b0 & 0x70 != 0 {
            return Err(WsError::Protocol(
                "reserved bits set (no extension was negotiated)",
            ));
        }
        let op = Opcode::from_bits(b0 & 0x0F).ok_or(WsError::Protocol("an unknown opcode"))?;
        if b1 & 0x80 == 0 {
            return Err(WsError::Protocol("an unmasked frame from a client"));
        }
        let fin = b0 & 0x80 != 0;
        let ext = match b1 & 0x7F {
            126 => 2,
            127 => 8,
            _ => 0,
        };
        self.need(2 + ext + 4, false)?;
        let h = &self.head[self.start..self.start + 2 + ext + 4];
        let len = match ext {
            0 => u64::from(b1 & 0x7F),
            2 => u64::from(u16::from_be_bytes([h[2], h[3]])),
            _ => {
                let mut b = [0u8; 8];
                b.copy_from_slice(&h[2..10]);
                let n = u64::from_be_bytes(b);
                if n >> 63 != 0 {
                    return Err(WsError::Protocol("a 64-bit length with its top bit set"));
                }
                n
            }
        };
        let mask = [h[2 + ext], h[3 + ext], h[4 + ext], h[5 + ext]];
        self.start += 2 + ext + 4;
        if op.is_control() && (!fin || len > MAX_CONTROL as u64) {
            return Err(WsError::Protocol(
                "a control frame fragmented or over 125 bytes",
            ));
        }
        if len > self.max_message as u64 {
            return Err(WsError::TooLarge {
                len,
                max: self.max_message,
            });
        }
        Ok((fin, op, len as usize, mask))
    }

    /// Reads a frame's payload into `dst` (buffered bytes first, then straight from the
    /// socket) and unmasks it.
    fn payload_into(&mut self, dst: &mut [u8], mask: [u8; 4]) -> Result<(), WsError> {
        let have = (self.end - self.start).min(dst.len());
        dst[..have].copy_from_slice(&self.head[self.start..self.start + have]);
        self.start += have;
        unmask(&mut dst[..have], mask, 0);
        let mut at = have;
        while at < dst.len() {
            match self.stream.read(&mut dst[at..]) {
                Ok(0) => return Err(WsError::Io(io::ErrorKind::UnexpectedEof.into())),
                Ok(n) => {
                    unmask(&mut dst[at..at + n], mask, at);
                    at += n;
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(WsError::Io(e)),
            }
        }
        Ok(())
    }
}

/// A client's frame: `payload` masked with `mask` behind a header of `b0` (FIN, RSV,
/// opcode) and the shortest length form; for tests and the fuzz target's seeds.
pub fn client_frame(b0: u8, payload: &[u8], mask: [u8; 4]) -> Vec<u8> {
    let mut f = vec![b0];
    match payload.len() {
        n @ 0..=125 => f.push(0x80 | n as u8),
        n @ 126..=0xFFFF => {
            f.push(0x80 | 126);
            f.extend_from_slice(&(n as u16).to_be_bytes());
        }
        n => {
            f.push(0x80 | 127);
            f.extend_from_slice(&(n as u64).to_be_bytes());
        }
    }
    f.extend_from_slice(&mask);
    let at = f.len();
    f.extend_from_slice(payload);
    unmask(&mut f[at..], mask, 0);
    f
}

/// An in-memory stream that hands out at most `chunk` bytes per read (0: all), for tests
/// and the fuzz target: reads split frames and headers anywhere.
#[derive(Debug, Default)]
pub struct Scripted {
    /// What the client sent.
    pub input: Vec<u8>,
    /// How far it has been read.
    pub at: usize,
    /// Most bytes per read (0: no limit).
    pub chunk: usize,
    /// What the server wrote.
    pub written: Vec<u8>,
}

impl Read for Scripted {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let left = self.input.len() - self.at;
        let mut n = left.min(buf.len());
        if self.chunk > 0 {
            n = n.min(self.chunk);
        }
        buf[..n].copy_from_slice(&self.input[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
}

impl Write for Scripted {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.written.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: [u8; 4] = [0x37, 0xfa, 0x21, 0x3d];
    const FIN_BIN: u8 = 0x82;

    fn conn(input: Vec<u8>, chunk: usize, max: usize) -> Conn<Scripted> {
        Conn::new(
            Scripted {
                input,
                chunk,
                ..Scripted::default()
            },
            &[],
            max,
        )
    }

    fn bytes(n: usize, seed: u8) -> Vec<u8> {
        (0..n)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect()
    }

    #[test]
    fn unmasking_in_pieces_at_any_phase_is_the_bytewise_xor() {
        let data = bytes(1000, 3);
        let want: Vec<u8> = data.iter().enumerate().map(|(i, b)| b ^ M[i % 4]).collect();
        for split in [0, 1, 2, 3, 5, 31, 32, 33, 999] {
            let mut got = data.clone();
            let (a, b) = got.split_at_mut(split);
            unmask(a, M, 0);
            unmask(b, M, split);
            assert_eq!(got, want, "split at {split}");
        }
    }

    #[test]
    fn messages_of_every_length_form_read_back_however_the_socket_splits_them() {
        let sizes = [0usize, 5, 125, 126, 300, 65_535, 65_536, 200_003];
        let mut input = Vec::new();
        for (i, &n) in sizes.iter().enumerate() {
            input.extend(client_frame(FIN_BIN, &bytes(n, i as u8), M));
        }
        for chunk in [0, 1, 7, 4096, 65_537] {
            let mut c = conn(input.clone(), chunk, 1 << 20);
            for (i, &n) in sizes.iter().enumerate() {
                assert_eq!(
                    c.read().unwrap(),
                    Message::Binary(&bytes(n, i as u8)),
                    "message {i} ({n} bytes), reads of {chunk}"
                );
            }
            assert!(matches!(c.read(), Err(WsError::Eof)));
        }
    }

    #[test]
    fn fragments_are_joined_and_pings_between_them_answered() {
        let mut input = client_frame(0x02, b"abc", M); // binary, not final
        input.extend(client_frame(0x89, b"are you there", M)); // ping
        input.extend(client_frame(0x00, b"def", [1, 2, 3, 4])); // continuation
        input.extend(client_frame(0x8A, b"", M)); // pong: dropped
        input.extend(client_frame(0x80, b"gh", M)); // final continuation
        input.extend(client_frame(0x81, "é".as_bytes(), M)); // text
        input.extend(client_frame(0x88, &1000u16.to_be_bytes(), M)); // close
        let mut c = conn(input, 3, 1 << 10);
        assert_eq!(c.read().unwrap(), Message::Binary(b"abcdefgh"));
        assert_eq!(c.read().unwrap(), Message::Text("é".as_bytes()));
        assert_eq!(c.read().unwrap(), Message::Close(Some(1000)));
        assert!(c.close_sent());
        let mut pong = vec![0x8A, 13];
        pong.extend_from_slice(b"are you there");
        let close = [0x88, 2, 0x03, 0xE8];
        assert_eq!(c.get_mut().written, [pong, close.to_vec()].concat());
    }

    #[test]
    fn frames_a_client_may_not_send_are_protocol_errors() {
        let cases: [(&str, Vec<u8>); 7] = [
            ("unmasked", vec![FIN_BIN, 1, 0]),
            ("reserved bits", client_frame(0xC2, b"x", M)),
            ("opcode 3", client_frame(0x83, b"x", M)),
            ("continuation first", client_frame(0x80, b"x", M)),
            ("long ping", client_frame(0x89, &[0; 126], M)),
            ("fragmented close", client_frame(0x08, b"", M)),
            ("1-byte close", client_frame(0x88, b"x", M)),
        ];
        for (what, input) in cases {
            let mut c = conn(input, 0, 1 << 10);
            assert!(matches!(c.read(), Err(WsError::Protocol(_))), "{what}");
        }
        let mut two = client_frame(0x02, b"a", M);
        two.extend(client_frame(FIN_BIN, b"b", M));
        assert!(matches!(conn(two, 0, 64).read(), Err(WsError::Protocol(_))));
        let mut top = vec![FIN_BIN, 0x80 | 127, 0x80, 0, 0, 0, 0, 0, 0, 1];
        top.extend_from_slice(&M);
        assert!(matches!(conn(top, 0, 64).read(), Err(WsError::Protocol(_))));
    }

    #[test]
    fn a_message_over_the_limit_is_refused_from_its_header() {
        // Only the header is there: refused before any payload is read or allocated.
        let mut head = client_frame(FIN_BIN, &[0; 70_000], M);
        head.truncate(14);
        let mut c = conn(head, 0, 65_536);
        match c.read() {
            Err(WsError::TooLarge { len, max }) => assert_eq!((len, max), (70_000, 65_536)),
            other => panic!("{other:?}"),
        }
        assert!(c.msg.capacity() < 70_000);
        // Fragments that add up past the limit.
        let mut input = client_frame(0x02, &[1; 40], M);
        input.extend(client_frame(0x80, &[1; 40], M));
        assert!(matches!(
            conn(input, 0, 64).read(),
            Err(WsError::TooLarge { len: 80, .. })
        ));
    }

    #[test]
    fn an_end_of_stream_is_clean_between_frames_only() {
        assert!(matches!(conn(Vec::new(), 0, 64).read(), Err(WsError::Eof)));
        let mut cut = client_frame(FIN_BIN, b"hello", M);
        cut.pop();
        match conn(cut, 0, 64).read() {
            Err(WsError::Io(e)) => assert_eq!(e.kind(), io::ErrorKind::UnexpectedEof),
            other => panic!("{other:?}"),
        }
        match conn(vec![FIN_BIN], 0, 64).read() {
            Err(WsError::Io(e)) => assert_eq!(e.kind(), io::ErrorKind::UnexpectedEof),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn bytes_read_with_the_upgrade_come_first() {
        let first = client_frame(FIN_BIN, &bytes(5000, 1), M);
        let second = client_frame(FIN_BIN, b"next", M);
        let stream = Scripted {
            input: second,
            ..Scripted::default()
        };
        let mut c = Conn::new(stream, &first, 1 << 16);
        assert_eq!(c.read().unwrap(), Message::Binary(&bytes(5000, 1)));
        assert_eq!(c.read().unwrap(), Message::Binary(b"next"));
    }

    #[test]
    fn sent_frames_are_final_unmasked_and_use_the_shortest_length() {
        let mut c = conn(Vec::new(), 0, 64);
        for n in [3usize, 300, 70_000] {
            c.get_mut().written.clear();
            c.send_binary(&vec![7; n]).unwrap();
            let w = &c.get_mut().written;
            let head: &[u8] = match n {
                3 => &[0x82, 3],
                300 => &[0x82, 126, 1, 44],
                _ => &[0x82, 127, 0, 0, 0, 0, 0, 1, 0x11, 0x70],
            };
            assert_eq!(&w[..head.len()], head);
            assert_eq!(w.len(), head.len() + n);
        }
        c.get_mut().written.clear();
        c.send_close(1011, &"é".repeat(100)).unwrap();
        c.send_close(1000, "twice").unwrap();
        let w = &c.get_mut().written;
        assert_eq!(
            (w[0], w[1] as usize, w.len()),
            (0x88, 124, 126),
            "one close, cut to fit"
        );
        assert_eq!(&w[2..4], &1011u16.to_be_bytes());
    }
}
