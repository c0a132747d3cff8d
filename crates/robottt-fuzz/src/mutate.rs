//! Generic mutators, guided by an input's field map: truncation at field boundaries, bit
//! flips, integer fields overwritten with boundary values (huge, zero, negative as
//! unsigned, off by one), NaN/Inf in float regions, splices, duplicated and deleted
//! ranges, appended bytes (docs/reliability.md, "Mutators").

use ttt_core::init::SplitMix64;

/// The PRNG of a campaign: splitmix64 (in-tree, reproducible across platforms).
#[derive(Debug, Clone)]
pub struct Rng(SplitMix64);

impl Rng {
    /// The generator of case `index` of a campaign seeded `seed`.
    pub fn for_case(seed: u64, index: u64) -> Self {
        let mut s = SplitMix64::new(seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        s.next_u64();
        Self(s)
    }

    /// A generator from a plain seed.
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    /// True with probability `num / den`.
    pub fn chance(&mut self, num: u64, den: u64) -> bool {
        self.next_u64() % den.max(1) < num
    }

    /// One element of a non-empty slice.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

/// What a region of an input holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A little-endian unsigned integer of `len` (1, 2, 4 or 8) bytes: a length, a count,
    /// an id, a dimension.
    Int,
    /// Little-endian f32 values (tensor data, state vectors).
    Floats,
    /// Opaque bytes (pixels, compressed data).
    Bytes,
    /// Text (names, JSON, TOML).
    Text,
}

/// A region of an input, found by a target's parser.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    /// First byte.
    pub offset: usize,
    /// Length in bytes.
    pub len: usize,
    /// What it holds.
    pub kind: Kind,
}

impl Field {
    /// A field.
    pub fn new(offset: usize, len: usize, kind: Kind) -> Self {
        Self { offset, len, kind }
    }
}

/// Largest input a mutation makes (bounds the campaign's own memory).
pub const MAX_INPUT: usize = 8 << 20;

/// Boundary values of an integer field of `width` bytes whose value is `cur`, in a
/// buffer of `len` bytes.
fn interesting(rng: &mut Rng, width: usize, cur: u64, len: usize) -> u64 {
    let max = if width >= 8 {
        u64::MAX
    } else {
        (1u64 << (8 * width)) - 1
    };
    let v = match rng.below(14) {
        0 => 0,
        1 => 1,
        2 => max,
        3 => max - 1,
        4 => max / 2 + 1, // the sign bit: -2^(n-1) as unsigned
        5 => cur.wrapping_add(1),
        6 => cur.wrapping_sub(1),
        7 => cur.wrapping_mul(2),
        8 => cur << 8,
        9 => len as u64,
        10 => (len as u64).wrapping_add(1 + rng.below(64) as u64),
        11 => 1 << rng.below(8 * width),
        12 => u64::from(u32::MAX) + 1,
        _ => rng.next_u64(),
    };
    v & max
}

/// Special f32 values for float regions.
const SPECIAL_F32: [f32; 9] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    -0.0,
    f32::MAX,
    f32::MIN,
    1e-45,
    1e30,
    -1e30,
];

/// A NaN, an infinity or another special f32.
pub fn special_f32(rng: &mut Rng) -> f32 {
    *rng.pick(&SPECIAL_F32)
}

/// Overwrites the integer at `f` with a boundary value.
pub fn overwrite_int(buf: &mut [u8], f: Field, rng: &mut Rng) {
    let w = f.len.min(8);
    let Some(slot) = buf.get(f.offset..f.offset + w).filter(|_| w > 0) else {
        return;
    };
    let mut cur = [0u8; 8];
    cur[..w].copy_from_slice(slot);
    let v = interesting(rng, w, u64::from_le_bytes(cur), buf.len());
    buf[f.offset..f.offset + w].copy_from_slice(&v.to_le_bytes()[..w]);
}

/// Writes a special f32 at an aligned slot of the float region `f`.
pub fn poison_float(buf: &mut [u8], f: Field, rng: &mut Rng) {
    let n = f.len / 4;
    if n == 0 {
        return;
    }
    let at = f.offset + 4 * rng.below(n);
    if let Some(slot) = buf.get_mut(at..at + 4) {
        slot.copy_from_slice(&special_f32(rng).to_le_bytes());
    }
}

/// A position in `0..=len`, often a field boundary.
fn position(rng: &mut Rng, len: usize, fields: &[Field]) -> usize {
    if !fields.is_empty() && rng.chance(2, 3) {
        let f = rng.pick(fields);
        let p = match rng.below(3) {
            0 => f.offset,
            1 => f.offset + f.len,
            _ => f.offset + rng.below(f.len.max(1)),
        };
        p.min(len)
    } else {
        rng.below(len + 1)
    }
}

/// One generic mutation of `buf` in place.
fn one(buf: &mut Vec<u8>, fields: &[Field], corpus: &[Vec<u8>], rng: &mut Rng) {
    let of =
        |kind: Kind| -> Vec<Field> { fields.iter().copied().filter(|f| f.kind == kind).collect() };
    match rng.below(12) {
        0 => {
            let at = position(rng, buf.len(), fields);
            buf.truncate(at);
        }
        1 | 2 => {
            let ints = of(Kind::Int);
            if ints.is_empty() {
                return;
            }
            let f = *rng.pick(&ints);
            overwrite_int(buf, f, rng);
        }
        3 => {
            let floats = of(Kind::Floats);
            if floats.is_empty() {
                return;
            }
            let f = *rng.pick(&floats);
            poison_float(buf, f, rng);
        }
        4 | 5 => {
            if buf.is_empty() {
                return;
            }
            let at = rng.below(buf.len());
            buf[at] ^= 1 << rng.below(8);
        }
        6 => {
            if buf.is_empty() {
                return;
            }
            let at = position(rng, buf.len() - 1, fields);
            buf[at] = *rng.pick(&[0u8, 0xff, 0x7f, 0x80, b'"', b'[', b'9', b'\n']);
        }
        7 => {
            // Splice: our head, another input's tail.
            let other = rng.pick(corpus);
            let a = position(rng, buf.len(), fields);
            let b = rng.below(other.len() + 1);
            buf.truncate(a);
            buf.extend_from_slice(&other[b..]);
        }
        8 => {
            // Duplicate a range (a record, a field) right after itself.
            let (a, b) = range(rng, buf.len(), fields);
            let copy = buf[a..b].to_vec();
            buf.splice(b..b, copy);
        }
        9 => {
            let (a, b) = range(rng, buf.len(), fields);
            buf.drain(a..b);
        }
        10 => {
            let at = position(rng, buf.len(), fields);
            let n = 1 + rng.below(16);
            let junk: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
            buf.splice(at..at, junk);
        }
        _ => {
            // Lengths enlarged: bytes past the end.
            let n = 1 + rng.below(256);
            buf.extend((0..n).map(|_| rng.next_u64() as u8));
        }
    }
}

/// A range `a..b` of at most 4 KiB, often a whole field.
fn range(rng: &mut Rng, len: usize, fields: &[Field]) -> (usize, usize) {
    if !fields.is_empty() && rng.chance(1, 2) {
        let f = rng.pick(fields);
        let a = f.offset.min(len);
        return (a, (f.offset + f.len).min(len).min(a + 4096));
    }
    let a = rng.below(len + 1);
    let b = (a + rng.below(4097)).min(len);
    (a, b)
}

/// `input` with 1 to 4 generic mutations (see the module docs).
pub fn generic(input: &[u8], fields: &[Field], corpus: &[Vec<u8>], rng: &mut Rng) -> Vec<u8> {
    let mut buf = input.to_vec();
    let n = 1 + rng.below(4);
    for _ in 0..n {
        // Field offsets hold until a length-changing mutation; after one, they are hints.
        one(&mut buf, fields, corpus, rng);
        if buf.len() > MAX_INPUT {
            buf.truncate(MAX_INPUT);
        }
    }
    buf
}

/// A little-endian reader that records the field map of what it reads (the targets'
/// parsers use it to find the fields of a valid input).
#[derive(Debug)]
pub struct Walker<'a> {
    /// The input.
    pub bytes: &'a [u8],
    /// Next byte.
    pub pos: usize,
    /// Fields read so far.
    pub fields: Vec<Field>,
}

impl<'a> Walker<'a> {
    /// A walker at `pos` of `bytes`.
    pub fn new(bytes: &'a [u8], pos: usize) -> Self {
        Self {
            bytes,
            pos,
            fields: Vec::new(),
        }
    }

    /// An integer of `width` bytes (recorded as [`Kind::Int`]).
    pub fn int(&mut self, width: usize) -> Option<u64> {
        let b = self.bytes.get(self.pos..self.pos.checked_add(width)?)?;
        let mut a = [0u8; 8];
        a[..width].copy_from_slice(b);
        self.fields.push(Field::new(self.pos, width, Kind::Int));
        self.pos += width;
        Some(u64::from_le_bytes(a))
    }

    /// `n` bytes recorded as `kind`.
    pub fn region(&mut self, n: usize, kind: Kind) -> Option<&'a [u8]> {
        let b = self.bytes.get(self.pos..self.pos.checked_add(n)?)?;
        self.fields.push(Field::new(self.pos, n, kind));
        self.pos += n;
        Some(b)
    }

    /// A `u32`-length-prefixed string.
    pub fn string(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.int(4)?).ok()?;
        self.region(n, Kind::Text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_reproduce_and_stay_bounded() {
        let input: Vec<u8> = (0..200u8).collect();
        let fields = [
            Field::new(0, 8, Kind::Int),
            Field::new(8, 64, Kind::Floats),
            Field::new(72, 100, Kind::Bytes),
        ];
        let corpus = vec![input.clone()];
        for i in 0..2000 {
            let a = generic(&input, &fields, &corpus, &mut Rng::for_case(7, i));
            let b = generic(&input, &fields, &corpus, &mut Rng::for_case(7, i));
            assert_eq!(a, b, "case {i} reproduces");
            assert!(a.len() <= MAX_INPUT);
        }
        let mut w = Walker::new(&[3, 0, 0, 0, b'a', b'b', b'c', 9], 0);
        assert_eq!(w.string(), Some(&b"abc"[..]));
        assert_eq!(w.int(1), Some(9));
        assert_eq!(w.int(1), None);
        assert_eq!(w.fields.len(), 3);
    }
}
