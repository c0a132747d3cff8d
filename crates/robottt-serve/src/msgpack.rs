//! msgpack for the openpi endpoint (docs/robots.md "openpi clients"), bounded: a reader
//! that borrows from the frame and checks every length against the bytes left before it
//! takes anything, within a depth and a value budget; a writer; and numpy arrays in
//! `openpi_client.msgpack_numpy`'s encoding (a map with the bin keys `__ndarray__`,
//! `data`, `dtype`, `shape`; scalars with `__npgeneric__`).
//!
//! The markers and writers are `rmp`'s. The tree is ours: rmpv's reader allocates one
//! node per element with no count limit, so a 64 MiB frame of nils would cost gigabytes.

use rmp::Marker;

use crate::error::{Error, Result};

/// Deepest nesting read (an openpi observation is 4 deep: obs → images → array → shape).
pub const MAX_DEPTH: usize = 16;
/// Most values in one frame (an ALOHA observation has about 40).
pub const MAX_VALUES: usize = 4096;
/// Most dimensions of a numpy array.
pub const MAX_NDIM: usize = 8;

/// One msgpack value, borrowing strings and bytes from the frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    /// nil.
    Nil,
    /// true / false.
    Bool(bool),
    /// An integer that fits i64.
    Int(i64),
    /// An unsigned integer above `i64::MAX`.
    UInt(u64),
    /// float 32.
    F32(f32),
    /// float 64.
    F64(f64),
    /// str (valid UTF-8).
    Str(&'a str),
    /// bin.
    Bin(&'a [u8]),
    /// array.
    Array(Vec<Value<'a>>),
    /// map, in wire order (keys are not deduplicated here; [`Value::get`] refuses nothing).
    Map(Vec<(Value<'a>, Value<'a>)>),
    /// ext (type, data).
    Ext(i8, &'a [u8]),
}

impl<'a> Value<'a> {
    /// The msgpack type's name, for errors.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::UInt(_) => "int",
            Value::F32(_) | Value::F64(_) => "float",
            Value::Str(_) => "str",
            Value::Bin(_) => "bin",
            Value::Array(_) => "array",
            Value::Map(_) => "map",
            Value::Ext(..) => "ext",
        }
    }

    /// The entries, if a map.
    pub fn as_map(&self) -> Option<&[(Value<'a>, Value<'a>)]> {
        match self {
            Value::Map(m) => Some(m),
            _ => None,
        }
    }

    /// The value under the bin key `key` (msgpack-numpy's marker keys are bin).
    pub fn get_bin(&self, key: &[u8]) -> Option<&Value<'a>> {
        self.as_map()?.iter().find_map(|(k, v)| match k {
            Value::Bin(b) if *b == key => Some(v),
            _ => None,
        })
    }

    /// A non-negative integer.
    pub fn as_u64(&self) -> Option<u64> {
        match self {
            Value::Int(i) => u64::try_from(*i).ok(),
            Value::UInt(u) => Some(*u),
            _ => None,
        }
    }

    /// A number as f64 (ints too).
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::UInt(u) => Some(*u as f64),
            Value::F32(f) => Some(f64::from(*f)),
            Value::F64(f) => Some(*f),
            _ => None,
        }
    }
}

/// Reads one value that fills `frame` exactly.
pub fn decode(frame: &[u8]) -> Result<Value<'_>> {
    let mut r = Reader {
        buf: frame,
        pos: 0,
        values: 0,
    };
    let v = r.value(0)?;
    if r.pos != frame.len() {
        return Err(r.err(format!("{} bytes after the value", frame.len() - r.pos)));
    }
    Ok(v)
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    values: usize,
}

impl<'a> Reader<'a> {
    fn err(&self, reason: String) -> Error {
        Error::Msgpack {
            at: self.pos,
            reason,
        }
    }

    fn left(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if n > self.left() {
            return Err(self.err(format!(
                "truncated: {n} bytes declared, {} left",
                self.left()
            )));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// A big-endian unsigned integer of `n` (1, 2, 4 or 8) bytes.
    fn be(&mut self, n: usize) -> Result<u64> {
        Ok(self
            .take(n)?
            .iter()
            .fold(0u64, |acc, b| (acc << 8) | u64::from(*b)))
    }

    fn len(&mut self, n: usize) -> Result<usize> {
        let v = self.be(n)?;
        usize::try_from(v).map_err(|_| self.err(format!("length {v} does not fit")))
    }

    /// A container of `n` elements: every element takes at least one byte, and all of
    /// them count against the value budget, checked before anything is allocated.
    fn room(&self, n: usize, per: usize) -> Result<()> {
        if n.saturating_mul(per) > self.left() {
            return Err(self.err(format!(
                "truncated: {n} elements declared, {} bytes left",
                self.left()
            )));
        }
        if self.values.saturating_add(n.saturating_mul(per)) > MAX_VALUES {
            return Err(self.err(format!("more than {MAX_VALUES} values in one frame")));
        }
        Ok(())
    }

    fn str(&mut self, n: usize) -> Result<Value<'a>> {
        let at = self.pos;
        let b = self.take(n)?;
        std::str::from_utf8(b)
            .map(Value::Str)
            .map_err(|e| Error::Msgpack {
                at,
                reason: format!("str is not UTF-8: {e}"),
            })
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value<'a>> {
        self.room(n, 1)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(v))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value<'a>> {
        self.room(n, 2)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            v.push((k, self.value(depth + 1)?));
        }
        Ok(Value::Map(v))
    }

    fn ext(&mut self, n: usize) -> Result<Value<'a>> {
        let ty = self.take(1)?[0] as i8;
        Ok(Value::Ext(ty, self.take(n)?))
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>> {
        if depth >= MAX_DEPTH {
            return Err(self.err(format!("nested deeper than {MAX_DEPTH}")));
        }
        self.values += 1;
        if self.values > MAX_VALUES {
            return Err(self.err(format!("more than {MAX_VALUES} values in one frame")));
        }
        let byte = self
            .take(1)
            .map_err(|_| self.err("truncated: no marker".into()))?[0];
        Ok(match Marker::from_u8(byte) {
            Marker::FixPos(v) => Value::Int(i64::from(v)),
            Marker::FixNeg(v) => Value::Int(i64::from(v)),
            Marker::Null => Value::Nil,
            Marker::True => Value::Bool(true),
            Marker::False => Value::Bool(false),
            Marker::U8 => Value::Int(self.be(1)? as i64),
            Marker::U16 => Value::Int(self.be(2)? as i64),
            Marker::U32 => Value::Int(self.be(4)? as i64),
            Marker::U64 => {
                let v = self.be(8)?;
                i64::try_from(v).map_or(Value::UInt(v), Value::Int)
            }
            Marker::I8 => Value::Int(i64::from(self.be(1)? as u8 as i8)),
            Marker::I16 => Value::Int(i64::from(self.be(2)? as u16 as i16)),
            Marker::I32 => Value::Int(i64::from(self.be(4)? as u32 as i32)),
            Marker::I64 => Value::Int(self.be(8)? as i64),
            Marker::F32 => Value::F32(f32::from_bits(self.be(4)? as u32)),
            Marker::F64 => Value::F64(f64::from_bits(self.be(8)?)),
            Marker::FixStr(n) => self.str(usize::from(n))?,
            Marker::Str8 => {
                let n = self.len(1)?;
                self.str(n)?
            }
            Marker::Str16 => {
                let n = self.len(2)?;
                self.str(n)?
            }
            Marker::Str32 => {
                let n = self.len(4)?;
                self.str(n)?
            }
            Marker::Bin8 => Value::Bin({
                let n = self.len(1)?;
                self.take(n)?
            }),
            Marker::Bin16 => Value::Bin({
                let n = self.len(2)?;
                self.take(n)?
            }),
            Marker::Bin32 => Value::Bin({
                let n = self.len(4)?;
                self.take(n)?
            }),
            Marker::FixArray(n) => self.array(usize::from(n), depth)?,
            Marker::Array16 => {
                let n = self.len(2)?;
                self.array(n, depth)?
            }
            Marker::Array32 => {
                let n = self.len(4)?;
                self.array(n, depth)?
            }
            Marker::FixMap(n) => self.map(usize::from(n), depth)?,
            Marker::Map16 => {
                let n = self.len(2)?;
                self.map(n, depth)?
            }
            Marker::Map32 => {
                let n = self.len(4)?;
                self.map(n, depth)?
            }
            Marker::FixExt1 => self.ext(1)?,
            Marker::FixExt2 => self.ext(2)?,
            Marker::FixExt4 => self.ext(4)?,
            Marker::FixExt8 => self.ext(8)?,
            Marker::FixExt16 => self.ext(16)?,
            Marker::Ext8 => {
                let n = self.len(1)?;
                self.ext(n)?
            }
            Marker::Ext16 => {
                let n = self.len(2)?;
                self.ext(n)?
            }
            Marker::Ext32 => {
                let n = self.len(4)?;
                self.ext(n)?
            }
            Marker::Reserved => {
                self.pos -= 1;
                return Err(self.err(format!("0x{byte:02x} is not a msgpack marker")));
            }
        })
    }
}

/// Element type of a numpy array, from its `dtype.str` (`"<f4"`, `"|u1"`, `">f8"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    /// numpy's kind: `b` bool, `i` signed, `u` unsigned, `f` float.
    pub kind: u8,
    /// Bytes per element.
    pub size: usize,
    /// Byte order of multi-byte elements.
    pub big_endian: bool,
}

impl Dtype {
    /// Parses a numpy `dtype.str`; object, void, complex, strings and dates are refused.
    pub fn parse(s: &str) -> Result<Self, String> {
        let b = s.as_bytes();
        let (order, rest) = match b.first() {
            Some(c @ (b'<' | b'>' | b'|' | b'=')) => (*c, &b[1..]),
            _ => (b'|', b),
        };
        let (kind, digits) = match rest.split_first() {
            Some((k, d)) => (*k, d),
            None => return Err(format!("dtype {s:?} is not a numpy dtype string")),
        };
        let size = std::str::from_utf8(digits)
            .ok()
            .and_then(|d| d.parse::<usize>().ok());
        let ok = matches!(
            (kind, size),
            (b'b', Some(1)) | (b'i' | b'u', Some(1 | 2 | 4 | 8)) | (b'f', Some(2 | 4 | 8))
        );
        if !ok {
            return Err(format!(
                "dtype {s:?} is not supported (bool, int, uint, float only; \
                 object, void and complex are refused as openpi_client does)"
            ));
        }
        Ok(Self {
            kind,
            size: size.unwrap_or(1),
            big_endian: order == b'>',
        })
    }

    /// numpy's name of it (`float32`, `uint8`, ...), for errors.
    pub fn name(&self) -> String {
        match self.kind {
            b'b' => "bool".into(),
            b'i' => format!("int{}", self.size * 8),
            b'u' => format!("uint{}", self.size * 8),
            _ => format!("float{}", self.size * 8),
        }
    }
}

/// A numpy array as msgpack-numpy sends it: its bytes are borrowed, its length checked
/// against shape × itemsize.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    /// Element type.
    pub dtype: Dtype,
    /// Shape (C order).
    pub shape: Vec<usize>,
    /// `prod(shape) × dtype.size` bytes.
    pub data: &'a [u8],
}

impl<'a> NdArray<'a> {
    /// The array a value encodes; `Ok(None)` for a value that is not an `__ndarray__` map.
    pub fn from_value(v: &Value<'a>) -> Result<Option<Self>, String> {
        let Some(marker) = v.get_bin(b"__ndarray__") else {
            return Ok(None);
        };
        if *marker != Value::Bool(true) {
            return Err("__ndarray__ is not true".into());
        }
        let data = match v.get_bin(b"data") {
            Some(Value::Bin(b)) => *b,
            Some(other) => return Err(format!("array data is a {}, not bin", other.kind())),
            None => return Err("array without data".into()),
        };
        let dtype = match v.get_bin(b"dtype") {
            Some(Value::Str(s)) => Dtype::parse(s)?,
            Some(other) => return Err(format!("array dtype is a {}, not str", other.kind())),
            None => return Err("array without dtype".into()),
        };
        let dims = match v.get_bin(b"shape") {
            Some(Value::Array(a)) => a,
            Some(other) => return Err(format!("array shape is a {}, not array", other.kind())),
            None => return Err("array without shape".into()),
        };
        if dims.len() > MAX_NDIM {
            return Err(format!(
                "array of {} dimensions (at most {MAX_NDIM})",
                dims.len()
            ));
        }
        let mut shape = Vec::with_capacity(dims.len());
        let mut count: usize = 1;
        for d in dims {
            let n = d
                .as_u64()
                .and_then(|n| usize::try_from(n).ok())
                .ok_or_else(|| format!("array shape entry {d:?} is not a size"))?;
            count = count
                .checked_mul(n)
                .ok_or_else(|| "array shape overflows".to_string())?;
            shape.push(n);
        }
        let want = count.checked_mul(dtype.size);
        if want != Some(data.len()) {
            return Err(format!(
                "array of shape {shape:?} {} needs {} bytes, data has {}",
                dtype.name(),
                want.map_or("too many".into(), |w| w.to_string()),
                data.len()
            ));
        }
        Ok(Some(Self { dtype, shape, data }))
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as f32 (float16/32/64 of either byte order; nothing else).
    pub fn to_f32(&self) -> Result<Vec<f32>, String> {
        let be = self.dtype.big_endian;
        let chunks = self.data.chunks_exact(self.dtype.size.max(1));
        match (self.dtype.kind, self.dtype.size) {
            (b'f', 4) => Ok(chunks
                .map(|c| {
                    let b = [c[0], c[1], c[2], c[3]];
                    if be {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                })
                .collect()),
            (b'f', 8) => Ok(chunks
                .map(|c| {
                    let b = [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
                    (if be {
                        f64::from_be_bytes(b)
                    } else {
                        f64::from_le_bytes(b)
                    }) as f32
                })
                .collect()),
            _ => Err(format!(
                "{} values, a float32 or float64 array is needed",
                self.dtype.name()
            )),
        }
    }
}

/// A scalar a value encodes: the value itself, or the item of an `__npgeneric__` map.
pub fn scalar<'v, 'a>(v: &'v Value<'a>) -> &'v Value<'a> {
    match (v.get_bin(b"__npgeneric__"), v.get_bin(b"data")) {
        (Some(Value::Bool(true)), Some(item)) => item,
        _ => v,
    }
}

/// A msgpack writer into a `Vec` (writing to memory cannot fail, so nothing returns an
/// error); `rmp` picks the shortest encoding of each value.
#[derive(Debug, Default)]
pub struct Writer {
    /// What was written.
    pub buf: Vec<u8>,
}

impl Writer {
    /// A map header of `n` entries.
    pub fn map(&mut self, n: u32) -> &mut Self {
        let _ = rmp::encode::write_map_len(&mut self.buf, n);
        self
    }

    /// An array header of `n` elements.
    pub fn array(&mut self, n: u32) -> &mut Self {
        let _ = rmp::encode::write_array_len(&mut self.buf, n);
        self
    }

    /// A str.
    pub fn str(&mut self, s: &str) -> &mut Self {
        let _ = rmp::encode::write_str(&mut self.buf, s);
        self
    }

    /// A bin.
    pub fn bin(&mut self, b: &[u8]) -> &mut Self {
        let _ = rmp::encode::write_bin(&mut self.buf, b);
        self
    }

    /// A float 64.
    pub fn f64(&mut self, v: f64) -> &mut Self {
        let _ = rmp::encode::write_f64(&mut self.buf, v);
        self
    }

    /// An unsigned integer.
    pub fn uint(&mut self, v: u64) -> &mut Self {
        let _ = rmp::encode::write_uint(&mut self.buf, v);
        self
    }

    /// A bool.
    pub fn bool(&mut self, v: bool) -> &mut Self {
        let _ = rmp::encode::write_bool(&mut self.buf, v);
        self
    }

    /// nil.
    pub fn nil(&mut self) -> &mut Self {
        let _ = rmp::encode::write_nil(&mut self.buf);
        self
    }

    /// A float32 numpy array of `shape` in msgpack-numpy's encoding (little-endian
    /// `<f4`, the marker keys as bin).
    pub fn ndarray_f32(&mut self, shape: &[usize], values: &[f32]) -> &mut Self {
        self.map(4).bin(b"__ndarray__").bool(true).bin(b"data");
        let n = values.len() * 4;
        let _ = rmp::encode::write_bin_len(&mut self.buf, n as u32);
        self.buf.reserve(n);
        for v in values {
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
        self.ndarray_tail("<f4", shape)
    }

    /// A uint8 numpy array of `shape` (`|u1`, an image) in msgpack-numpy's encoding.
    pub fn ndarray_u8(&mut self, shape: &[usize], data: &[u8]) -> &mut Self {
        self.map(4)
            .bin(b"__ndarray__")
            .bool(true)
            .bin(b"data")
            .bin(data);
        self.ndarray_tail("|u1", shape)
    }

    /// The `dtype` and `shape` entries that end an array's map.
    fn ndarray_tail(&mut self, dtype: &str, shape: &[usize]) -> &mut Self {
        self.bin(b"dtype")
            .str(dtype)
            .bin(b"shape")
            .array(shape.len() as u32);
        for d in shape {
            self.uint(*d as u64);
        }
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn array_bytes(dtype: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
        let mut w = Writer::default();
        w.map(4)
            .bin(b"__ndarray__")
            .bool(true)
            .bin(b"data")
            .bin(data);
        w.bin(b"dtype")
            .str(dtype)
            .bin(b"shape")
            .array(shape.len() as u32);
        for d in shape {
            w.uint(*d as u64);
        }
        w.buf
    }

    #[test]
    fn every_kind_round_trips() {
        let mut w = Writer::default();
        w.map(8).str("s").str("héllo").str("b").bin(&[1, 2, 3]);
        w.str("i")
            .uint(300)
            .str("f")
            .f64(-1.5)
            .str("t")
            .bool(true)
            .str("n")
            .nil();
        w.str("a").array(2).uint(u64::MAX).uint(7);
        w.str("x").ndarray_f32(&[2, 1], &[0.5, -2.0]);
        let v = decode(&w.buf).unwrap();
        let m = v.as_map().unwrap();
        assert_eq!(m[0], (Value::Str("s"), Value::Str("héllo")));
        assert_eq!(m[1].1, Value::Bin(&[1, 2, 3]));
        assert_eq!(m[2].1, Value::Int(300));
        assert_eq!(m[3].1, Value::F64(-1.5));
        assert_eq!(m[4].1, Value::Bool(true));
        assert_eq!(m[5].1, Value::Nil);
        assert_eq!(
            m[6].1,
            Value::Array(vec![Value::UInt(u64::MAX), Value::Int(7)])
        );
        let a = NdArray::from_value(&m[7].1).unwrap().unwrap();
        assert_eq!(
            (a.shape.as_slice(), a.dtype.name()),
            (&[2, 1][..], "float32".into())
        );
        assert_eq!(a.to_f32().unwrap(), vec![0.5, -2.0]);
    }

    #[test]
    fn signed_and_float_markers_read_as_written_by_python() {
        // msgpack-python: -1 → 0xff, -200 → d1 ff 38, 1.5 as float32 → ca 3f c0 00 00.
        assert_eq!(decode(&[0xff]).unwrap(), Value::Int(-1));
        assert_eq!(decode(&[0xd1, 0xff, 0x38]).unwrap(), Value::Int(-200));
        assert_eq!(decode(&[0xca, 0x3f, 0xc0, 0, 0]).unwrap(), Value::F32(1.5));
        let nan = decode(&[0xcb, 0x7f, 0xf8, 0, 0, 0, 0, 0, 0]).unwrap();
        assert!(matches!(nan, Value::F64(f) if f.is_nan()));
    }

    #[test]
    fn truncated_frames_are_refused_wherever_they_end() {
        let mut w = Writer::default();
        w.map(2).str("state").ndarray_f32(&[3], &[1.0, 2.0, 3.0]);
        w.str("prompt").str("pick");
        for cut in 0..w.buf.len() {
            let e = decode(&w.buf[..cut]).unwrap_err().to_string();
            assert!(e.contains("truncated"), "cut at {cut}: {e}");
        }
        let mut long = w.buf.clone();
        long.push(0xc0);
        assert!(
            decode(&long)
                .unwrap_err()
                .to_string()
                .contains("1 bytes after")
        );
    }

    #[test]
    fn huge_declared_lengths_fail_before_allocating() {
        // bin32 / str32 / array32 / map32 / ext32 claiming 4 GiB, with 3 bytes behind them.
        for marker in [0xc6u8, 0xdb, 0xdd, 0xdf, 0xc9] {
            let frame = [marker, 0xff, 0xff, 0xff, 0xff, 1, 2, 3];
            let e = decode(&frame).unwrap_err().to_string();
            assert!(e.contains("truncated"), "{marker:#x}: {e}");
        }
        // An array of as many nils as the frame has bytes passes the length check but
        // not the value budget.
        let mut frame = vec![0xdd, 0, 0, 0x40, 0];
        frame.extend(std::iter::repeat_n(0xc0u8, 0x4000));
        let e = decode(&frame).unwrap_err().to_string();
        assert!(e.contains("more than 4096 values"), "{e}");
        let deep = [0x91u8; 64];
        assert!(decode(&deep).unwrap_err().to_string().contains("deeper"));
    }

    #[test]
    fn wrong_types_and_reserved_bytes_are_named() {
        let e = decode(&[0xc1]).unwrap_err().to_string();
        assert!(e.contains("0xc1 is not a msgpack marker"), "{e}");
        let e = decode(&[0xa2, 0xff, 0xfe]).unwrap_err().to_string();
        assert!(e.contains("not UTF-8"), "{e}");
        // JSON is not msgpack: '{' reads as the fixint 123, and the rest trails it.
        assert!(decode(b"{\"state\": 1}").is_err());
    }

    #[test]
    fn arrays_are_checked_against_shape_and_dtype() {
        let ok = array_bytes("|u1", &[2, 3], &[0; 6]);
        let a = NdArray::from_value(&decode(&ok).unwrap()).unwrap().unwrap();
        assert_eq!((a.len(), a.dtype.kind), (6, b'u'));
        let cases: [(&str, &[usize], usize, &str); 6] = [
            ("|u1", &[2, 3], 5, "needs 6 bytes, data has 5"),
            ("<f4", &[2], 4, "needs 8 bytes"),
            ("|O", &[1], 8, "not supported"),
            ("<c8", &[1], 8, "not supported"),
            ("|V4", &[1], 4, "not supported"),
            ("<f4", &[usize::MAX, 2], 0, "overflows"),
        ];
        for (dtype, shape, len, want) in cases {
            let frame = array_bytes(dtype, shape, &vec![0; len]);
            let v = decode(&frame).unwrap();
            let e = NdArray::from_value(&v).unwrap_err();
            assert!(e.contains(want), "{dtype} {shape:?}: {e}");
        }
        let frame = array_bytes("<i4", &[1], &[0; 4]);
        let ints = decode(&frame).unwrap();
        let e = NdArray::from_value(&ints)
            .unwrap()
            .unwrap()
            .to_f32()
            .unwrap_err();
        assert!(e.contains("int32"), "{e}");
    }

    #[test]
    fn nan_and_big_endian_floats_decode_as_sent() {
        let mut data = f64::NAN.to_be_bytes().to_vec();
        data.extend_from_slice(&2.5f64.to_be_bytes());
        let frame = array_bytes(">f8", &[2], &data);
        let v = decode(&frame).unwrap();
        let a = NdArray::from_value(&v).unwrap().unwrap();
        let f = a.to_f32().unwrap();
        assert!(f[0].is_nan() && f[1] == 2.5);
    }

    #[test]
    fn numpy_scalars_unwrap() {
        let mut w = Writer::default();
        w.map(3)
            .bin(b"__npgeneric__")
            .bool(true)
            .bin(b"data")
            .bool(true);
        w.bin(b"dtype").str("|b1");
        assert_eq!(*scalar(&decode(&w.buf).unwrap()), Value::Bool(true));
        assert_eq!(*scalar(&Value::Bool(false)), Value::Bool(false));
    }
}
