//! A minimal protobuf (proto3) wire codec and the descriptor sets of the log's schemas.
//!
//! The episode log encodes every channel as protobuf so that values are bit-exact
//! (floats are stored as their IEEE-754 bits) and Foxglove can decode them from the
//! `FileDescriptorSet` stored as each channel's schema. The codec is hand-written to keep
//! the dependency tree lean (the `foxglove` and `prost` crates pull in an async runtime
//! and code generation); it supports exactly the wire types the schemas use.
//!
//! Wire format reference: <https://protobuf.dev/programming-guides/encoding/>.

use crate::error::Error;

/// Protobuf wire type of a field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Wire {
    /// Base-128 varint (wire type 0).
    Varint,
    /// Varint length then bytes (wire type 2).
    Len,
    /// Little-endian 4 bytes (wire type 5).
    Fixed32,
}

impl Wire {
    fn code(self) -> u64 {
        match self {
            Wire::Varint => 0,
            Wire::Len => 2,
            Wire::Fixed32 => 5,
        }
    }
}

/// Appends protobuf fields to a byte buffer.
#[derive(Debug, Default)]
pub(crate) struct Encoder {
    buf: Vec<u8>,
}

impl Encoder {
    pub(crate) fn with_capacity(n: usize) -> Self {
        Self {
            buf: Vec::with_capacity(n),
        }
    }

    pub(crate) fn into_bytes(self) -> Vec<u8> {
        self.buf
    }

    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.buf.push((v as u8 & 0x7f) | 0x80);
            v >>= 7;
        }
        self.buf.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: Wire) {
        self.varint((u64::from(field) << 3) | wire.code());
    }

    /// `uint32`, `uint64`, `bool`, enum fields.
    pub(crate) fn uint(&mut self, field: u32, v: u64) {
        self.key(field, Wire::Varint);
        self.varint(v);
    }

    /// `int32` / `int64` fields (two's complement, sign-extended to 64 bits).
    pub(crate) fn int(&mut self, field: u32, v: i64) {
        self.key(field, Wire::Varint);
        self.varint(v as u64);
    }

    /// `fixed32` fields.
    pub(crate) fn fixed32(&mut self, field: u32, v: u32) {
        self.key(field, Wire::Fixed32);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// `bytes` and `string` fields.
    pub(crate) fn bytes(&mut self, field: u32, v: &[u8]) {
        self.key(field, Wire::Len);
        self.varint(v.len() as u64);
        self.buf.extend_from_slice(v);
    }

    /// A packed `repeated float` field.
    pub(crate) fn packed_f32(&mut self, field: u32, v: &[f32]) {
        self.key(field, Wire::Len);
        self.varint((v.len() * 4) as u64);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }

    /// An embedded message field.
    pub(crate) fn message(&mut self, field: u32, inner: &Encoder) {
        self.bytes(field, &inner.buf);
    }
}

/// One decoded field value, borrowing from the input.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Value<'a> {
    Varint(u64),
    /// A `fixed64`/`double` field; no schema of the log uses one, so it is only skipped.
    Fixed64,
    Len(&'a [u8]),
    Fixed32(u32),
}

impl<'a> Value<'a> {
    pub(crate) fn as_u64(self, what: &'static str) -> Result<u64, Error> {
        match self {
            Value::Varint(v) => Ok(v),
            _ => Err(Error::Decode(format!("{what}: expected a varint"))),
        }
    }

    pub(crate) fn as_u32(self, what: &'static str) -> Result<u32, Error> {
        let v = self.as_u64(what)?;
        u32::try_from(v).map_err(|_| Error::Decode(format!("{what}: {v} does not fit in 32 bits")))
    }

    pub(crate) fn as_i32(self, what: &'static str) -> Result<i32, Error> {
        // int32 is sign-extended to 64 bits on the wire; truncation recovers it.
        let v = self.as_u64(what)? as i64;
        i32::try_from(v).map_err(|_| Error::Decode(format!("{what}: {v} does not fit in int32")))
    }

    pub(crate) fn as_bool(self, what: &'static str) -> Result<bool, Error> {
        match self.as_u64(what)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(Error::Decode(format!("{what}: {v} is not a bool"))),
        }
    }

    pub(crate) fn as_fixed32(self, what: &'static str) -> Result<u32, Error> {
        match self {
            Value::Fixed32(v) => Ok(v),
            _ => Err(Error::Decode(format!("{what}: expected fixed32"))),
        }
    }

    pub(crate) fn as_bytes(self, what: &'static str) -> Result<&'a [u8], Error> {
        match self {
            Value::Len(v) => Ok(v),
            _ => Err(Error::Decode(format!(
                "{what}: expected a length-delimited field"
            ))),
        }
    }

    pub(crate) fn as_str(self, what: &'static str) -> Result<&'a str, Error> {
        std::str::from_utf8(self.as_bytes(what)?)
            .map_err(|_| Error::Decode(format!("{what}: not valid UTF-8")))
    }

    /// A packed `repeated float`, appended to `out`, at most `max` values in total.
    pub(crate) fn extend_packed_f32(
        self,
        what: &'static str,
        out: &mut Vec<f32>,
        max: usize,
    ) -> Result<(), Error> {
        let bytes = self.as_bytes(what)?;
        if bytes.len() % 4 != 0 {
            return Err(Error::Decode(format!(
                "{what}: packed float length {} is not a multiple of 4",
                bytes.len()
            )));
        }
        let n = bytes.len() / 4;
        if out.len() + n > max {
            return Err(Error::Limit {
                what,
                value: (out.len() + n) as u64,
                max: max as u64,
            });
        }
        out.extend(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        );
        Ok(())
    }
}

/// Iterates over the fields of one protobuf message, checking every length.
pub(crate) struct Fields<'a> {
    rest: &'a [u8],
}

impl<'a> Fields<'a> {
    pub(crate) fn new(buf: &'a [u8]) -> Self {
        Self { rest: buf }
    }

    fn varint(&mut self) -> Result<u64, Error> {
        let mut v = 0u64;
        for i in 0..10 {
            let Some((&b, rest)) = self.rest.split_first() else {
                return Err(Error::Decode("message ends inside a varint".into()));
            };
            self.rest = rest;
            v |= u64::from(b & 0x7f) << (7 * i);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(Error::Decode("varint longer than 10 bytes".into()))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], Error> {
        if n > self.rest.len() {
            return Err(Error::Decode(format!(
                "field of {n} bytes but only {} left in the message",
                self.rest.len()
            )));
        }
        let (head, tail) = self.rest.split_at(n);
        self.rest = tail;
        Ok(head)
    }

    fn field(&mut self) -> Result<(u32, Value<'a>), Error> {
        let key = self.varint()?;
        let number = u32::try_from(key >> 3)
            .map_err(|_| Error::Decode(format!("field number of key {key} too large")))?;
        let value = match key & 7 {
            0 => Value::Varint(self.varint()?),
            1 => {
                self.take(8)?;
                Value::Fixed64
            }
            2 => {
                let len = self.varint()?;
                let len = usize::try_from(len)
                    .map_err(|_| Error::Decode(format!("length {len} too large")))?;
                Value::Len(self.take(len)?)
            }
            5 => {
                let b = self.take(4)?;
                Value::Fixed32(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            }
            w => {
                return Err(Error::Decode(format!(
                    "unsupported wire type {w} in field {number}"
                )));
            }
        };
        Ok((number, value))
    }
}

impl<'a> Iterator for Fields<'a> {
    type Item = Result<(u32, Value<'a>), Error>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.rest.is_empty() {
            return None;
        }
        let r = self.field();
        if r.is_err() {
            self.rest = &[];
        }
        Some(r)
    }
}

// ---- descriptors -------------------------------------------------------------------------

/// `FieldDescriptorProto.Type` values used by the schemas.
#[derive(Debug, Clone, Copy)]
pub(crate) enum FieldType {
    Int64 = 3,
    Uint64 = 4,
    Int32 = 5,
    Fixed32 = 7,
    Bool = 8,
    String = 9,
    Message = 11,
    Bytes = 12,
    Uint32 = 13,
    Enum = 14,
    Float = 2,
}

/// One field of a message descriptor.
pub(crate) struct FieldDesc {
    pub name: &'static str,
    pub number: u32,
    pub ty: FieldType,
    pub repeated: bool,
    /// Fully qualified type name (`.pkg.Msg`) for message and enum fields.
    pub type_name: &'static str,
}

/// A message descriptor with optional nested enums (name, values).
pub(crate) struct MessageDesc {
    pub name: &'static str,
    pub fields: &'static [FieldDesc],
    pub enums: &'static [(&'static str, &'static [(&'static str, i32)])],
}

/// A `.proto` file descriptor.
pub(crate) struct FileDesc {
    pub name: &'static str,
    pub package: &'static str,
    pub dependencies: &'static [&'static str],
    pub messages: &'static [MessageDesc],
}

const fn field(
    name: &'static str,
    number: u32,
    ty: FieldType,
    repeated: bool,
    type_name: &'static str,
) -> FieldDesc {
    FieldDesc {
        name,
        number,
        ty,
        repeated,
        type_name,
    }
}

fn encode_file(f: &FileDesc) -> Encoder {
    // FileDescriptorProto: name 1, package 2, dependency 3, message_type 4, syntax 12.
    let mut e = Encoder::default();
    e.bytes(1, f.name.as_bytes());
    e.bytes(2, f.package.as_bytes());
    for d in f.dependencies {
        e.bytes(3, d.as_bytes());
    }
    for m in f.messages {
        // DescriptorProto: name 1, field 2, enum_type 4.
        let mut me = Encoder::default();
        me.bytes(1, m.name.as_bytes());
        for fd in m.fields {
            // FieldDescriptorProto: name 1, number 3, label 4, type 5, type_name 6, json_name 10.
            let mut fe = Encoder::default();
            fe.bytes(1, fd.name.as_bytes());
            fe.uint(3, u64::from(fd.number));
            fe.uint(4, if fd.repeated { 3 } else { 1 });
            fe.uint(5, fd.ty as u64);
            if !fd.type_name.is_empty() {
                fe.bytes(6, fd.type_name.as_bytes());
            }
            me.message(2, &fe);
        }
        for (ename, values) in m.enums {
            // EnumDescriptorProto: name 1, value 2 (EnumValueDescriptorProto: name 1, number 2).
            let mut ee = Encoder::default();
            ee.bytes(1, ename.as_bytes());
            for (vname, num) in *values {
                let mut ve = Encoder::default();
                ve.bytes(1, vname.as_bytes());
                ve.int(2, i64::from(*num));
                ee.message(2, &ve);
            }
            me.message(4, &ee);
        }
        e.message(4, &me);
    }
    e.bytes(12, b"proto3");
    e
}

/// A serialized `google.protobuf.FileDescriptorSet` holding `files` (dependencies first).
pub(crate) fn descriptor_set(files: &[&FileDesc]) -> Vec<u8> {
    let mut set = Encoder::default();
    for f in files {
        set.message(1, &encode_file(f));
    }
    set.into_bytes()
}

use FieldType as T;

/// `google/protobuf/timestamp.proto`.
pub(crate) static TIMESTAMP_PROTO: FileDesc = FileDesc {
    name: "google/protobuf/timestamp.proto",
    package: "google.protobuf",
    dependencies: &[],
    messages: &[MessageDesc {
        name: "Timestamp",
        fields: &[
            field("seconds", 1, T::Int64, false, ""),
            field("nanos", 2, T::Int32, false, ""),
        ],
        enums: &[],
    }],
};

/// `foxglove/RawImage.proto` (the field numbers of Foxglove's published schema).
pub(crate) static RAW_IMAGE_PROTO: FileDesc = FileDesc {
    name: "foxglove/RawImage.proto",
    package: "foxglove",
    dependencies: &["google/protobuf/timestamp.proto"],
    messages: &[MessageDesc {
        name: "RawImage",
        fields: &[
            field(
                "timestamp",
                1,
                T::Message,
                false,
                ".google.protobuf.Timestamp",
            ),
            field("frame_id", 7, T::String, false, ""),
            field("width", 2, T::Fixed32, false, ""),
            field("height", 3, T::Fixed32, false, ""),
            field("encoding", 4, T::String, false, ""),
            field("step", 5, T::Fixed32, false, ""),
            field("data", 6, T::Bytes, false, ""),
        ],
        enums: &[],
    }],
};

/// `robottt/JointVector.proto`: joint-space vectors (state, applied target).
pub(crate) static JOINT_VECTOR_PROTO: FileDesc = FileDesc {
    name: "robottt/JointVector.proto",
    package: "robottt",
    dependencies: &[],
    messages: &[MessageDesc {
        name: "JointVector",
        fields: &[field("position", 1, T::Float, true, "")],
        enums: &[],
    }],
};

/// `robottt/ActionChunk.proto`: an H × A action chunk, row-major.
pub(crate) static ACTION_CHUNK_PROTO: FileDesc = FileDesc {
    name: "robottt/ActionChunk.proto",
    package: "robottt",
    dependencies: &[],
    messages: &[MessageDesc {
        name: "ActionChunk",
        fields: &[
            field("horizon", 1, T::Uint32, false, ""),
            field("action_dim", 2, T::Uint32, false, ""),
            field("data", 3, T::Float, true, ""),
        ],
        enums: &[],
    }],
};

/// `robottt/Step.proto`: the per-step flags.
pub(crate) static STEP_PROTO: FileDesc = FileDesc {
    name: "robottt/Step.proto",
    package: "robottt",
    dependencies: &[],
    messages: &[MessageDesc {
        name: "Step",
        fields: &[
            field("index", 1, T::Uint64, false, ""),
            field("is_first", 2, T::Bool, false, ""),
            field("context_only", 3, T::Bool, false, ""),
            field("supervise", 4, T::Bool, false, ""),
            field("source", 5, T::Enum, false, ".robottt.Step.Source"),
            field("stage", 6, T::Int32, false, ""),
        ],
        enums: &[(
            "Source",
            &[
                ("EXPERT", 0),
                ("POLICY", 1),
                ("CORRECTION", 2),
                ("HUMAN_VIDEO", 3),
            ],
        )],
    }],
};

/// `robottt/Latency.proto`: policy latency of one step.
pub(crate) static LATENCY_PROTO: FileDesc = FileDesc {
    name: "robottt/Latency.proto",
    package: "robottt",
    dependencies: &[],
    messages: &[MessageDesc {
        name: "Latency",
        fields: &[field("latency_ns", 1, T::Uint64, false, "")],
        enums: &[],
    }],
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varint_and_fields_round_trip() {
        let mut e = Encoder::default();
        e.uint(1, 300);
        e.int(2, -5);
        e.fixed32(3, 0xdead_beef);
        e.bytes(4, b"abc");
        e.packed_f32(5, &[1.5, -0.0, f32::MIN_POSITIVE]);
        e.uint(6, u64::MAX);
        let bytes = e.into_bytes();
        let fields: Vec<_> = Fields::new(&bytes).collect::<Result<_, _>>().unwrap();
        assert_eq!(fields.len(), 6);
        assert_eq!(fields[0].1.as_u64("a").unwrap(), 300);
        assert_eq!(fields[1].1.as_i32("b").unwrap(), -5);
        assert_eq!(fields[2].1.as_fixed32("c").unwrap(), 0xdead_beef);
        assert_eq!(fields[3].1.as_str("d").unwrap(), "abc");
        let mut f = Vec::new();
        fields[4].1.extend_packed_f32("e", &mut f, 3).unwrap();
        assert_eq!(
            f.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            [1.5f32, -0.0, f32::MIN_POSITIVE].map(f32::to_bits)
        );
        assert_eq!(fields[5].1.as_u64("f").unwrap(), u64::MAX);
        // The bound on packed floats is enforced.
        let mut g = Vec::new();
        assert!(matches!(
            fields[4].1.extend_packed_f32("e", &mut g, 2),
            Err(Error::Limit { .. })
        ));
    }

    #[test]
    fn truncated_and_bad_fields_are_errors() {
        let mut e = Encoder::default();
        e.bytes(1, &[7u8; 20]);
        let bytes = e.into_bytes();
        for cut in 0..bytes.len() {
            let r: Result<Vec<_>, _> = Fields::new(&bytes[..cut]).collect();
            assert!(cut == 0 || r.is_err(), "cut at {cut} decoded");
        }
        // wire type 3 (groups) is refused, as is an 11-byte varint.
        assert!(Fields::new(&[0x0b]).next().unwrap().is_err());
        assert!(
            Fields::new(&[
                0x08, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01
            ])
            .next()
            .unwrap()
            .is_err()
        );
    }

    #[test]
    fn descriptor_set_names_the_files() {
        let set = descriptor_set(&[&TIMESTAMP_PROTO, &RAW_IMAGE_PROTO]);
        let files: Vec<_> = Fields::new(&set).collect::<Result<_, _>>().unwrap();
        assert_eq!(files.len(), 2);
        let first = files[0].1.as_bytes("file").unwrap();
        let (n, name) = Fields::new(first).next().unwrap().unwrap();
        assert_eq!(n, 1);
        assert_eq!(
            name.as_str("name").unwrap(),
            "google/protobuf/timestamp.proto"
        );
    }
}
