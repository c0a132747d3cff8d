//! `openpi`: one observation frame of the daemon's openpi websocket endpoint (docs/robots.md,
//! "openpi clients"), through the whole request path: the bounded msgpack reader
//! (`msgpack::decode`), the ALOHA-convention parse (`request::parse`) and a connection's
//! [`Session::handle`] with the null policy, the camera map and the guard. The seeds are
//! observations made with the endpoint's own writer; the structured mutations rewrite the
//! decoded tree (keys, dtypes, shapes, nesting, huge counts) and encode it again, so that
//! cases get past the decoder into the parse and the session.
//!
//! A frame that is served must answer with a msgpack map holding `server_timing`, and an
//! acted one with `horizon × action_dim` finite actions; anything else is a violation.

use std::collections::BTreeMap;
use std::sync::Arc;

use robot_io::clock::ManualClock;
use robot_io::guard::ActionGuard;
use robot_io::payload::ObservationSpec;
use robot_io::robot::{ActionLayout, RobotModel};
use robottt_serve::daemon::Daemon;
use robottt_serve::engine::{Engine, Shape};
use robottt_serve::msgpack::{self, MAX_DEPTH, NdArray, Value, Writer};
use robottt_serve::openpi::CameraMap;
use robottt_serve::openpi::request::{self, Session};

use crate::engine::{Outcome, Target};
use crate::error::{Error, Result};
use crate::mutate::{Field, Kind, Rng};

/// The station's robot (the guard's joint limits), compiled in so the binary runs anywhere.
const URDF: &str = include_str!("../../../../assets/yam_bimanual.urdf");

const STATE_DIM: usize = 14;
const HORIZON: usize = 2;
const SIDE: usize = 4;
/// How many seeds [`Openpi::seeds`] makes.
const SEEDS: usize = 4;

/// The openpi target: one session that lives across cases, as a connection does.
pub struct Openpi {
    session: Session<ManualClock>,
    map: Arc<CameraMap>,
    now: u64,
}

impl std::fmt::Debug for Openpi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Openpi").field("now", &self.now).finish()
    }
}

impl Openpi {
    /// The target: a null policy of 14 joints and two 4×4 cameras, fed by three openpi
    /// camera names (one ignored).
    pub fn new() -> Result<Self> {
        let fail = |e: String| Error::seed("openpi", e);
        let model = RobotModel::from_urdf_str(URDF).map_err(|e| fail(e.to_string()))?;
        let layout = ActionLayout::yam_bimanual(&model).map_err(|e| fail(e.to_string()))?;
        let guard =
            ActionGuard::new(layout, vec![0.1; STATE_DIM]).map_err(|e| fail(e.to_string()))?;
        let cams = vec!["cam0".to_string(), "cam1".to_string()];
        let engine = Engine::null(Shape {
            spec: ObservationSpec {
                state_dim: STATE_DIM as u32,
                n_cams: 2,
                height: SIDE as u32,
                width: SIDE as u32,
            },
            horizon: HORIZON,
            action_dim: STATE_DIM,
            camera_names: cams.clone(),
        });
        let daemon = Daemon::new(
            engine,
            guard,
            ManualClock::new(1_000),
            Some(200_000_000),
            None,
        )
        .map_err(|e| fail(e.to_string()))?;
        let names: BTreeMap<String, String> = [("cam_high", "cam1"), ("cam_left_wrist", "cam0")]
            .into_iter()
            .map(|(a, b)| (a.into(), b.into()))
            .collect();
        let map =
            CameraMap::new(&names, &["cam_low".into()], &cams).map_err(|e| fail(e.to_string()))?;
        let map = Arc::new(map);
        Ok(Self {
            session: Session::new(daemon, map.clone(), "pick".into()),
            map,
            now: 1_000,
        })
    }
}

/// An image in msgpack-numpy's encoding, `|u1` of `shape`.
fn image(w: &mut Writer, shape: &[usize], fill: u8) {
    let n: usize = shape.iter().product();
    let data: Vec<u8> = (0..n).map(|i| fill.wrapping_add(i as u8)).collect();
    w.ndarray_u8(shape, &data);
}

/// An ALOHA-style observation frame.
fn observation(
    list_state: bool,
    cams: &[(&str, &[usize])],
    extra: &[(&str, bool)],
    prompt: Option<&str>,
) -> Vec<u8> {
    let mut w = Writer::default();
    w.map(2 + extra.len() as u32 + u32::from(prompt.is_some()));
    let q: Vec<f32> = (0..STATE_DIM).map(|i| 0.02 * i as f32).collect();
    w.str("state");
    if list_state {
        w.array(STATE_DIM as u32);
        for v in &q {
            w.f64(f64::from(*v));
        }
    } else {
        w.ndarray_f32(&[STATE_DIM], &q);
    }
    w.str("images").map(cams.len() as u32);
    for (i, (name, shape)) in cams.iter().enumerate() {
        w.str(name);
        image(&mut w, shape, 17 * i as u8);
    }
    if let Some(p) = prompt {
        w.str("prompt").str(p);
    }
    for (k, v) in extra {
        w.str(k).bool(*v);
    }
    w.buf
}

/// Writes `v` back as msgpack (ext as nil: the endpoint refuses both).
fn encode(v: &Value<'_>, w: &mut Writer) {
    match v {
        Value::Nil | Value::Ext(..) => {
            w.nil();
        }
        Value::Bool(b) => {
            w.bool(*b);
        }
        Value::Int(i) if *i >= 0 => {
            w.uint(*i as u64);
        }
        Value::Int(i) => {
            w.buf.push(0xd3);
            w.buf.extend_from_slice(&i.to_be_bytes());
        }
        Value::UInt(u) => {
            w.uint(*u);
        }
        Value::F32(f) => {
            w.buf.push(0xca);
            w.buf.extend_from_slice(&f.to_be_bytes());
        }
        Value::F64(f) => {
            w.f64(*f);
        }
        Value::Str(s) => {
            w.str(s);
        }
        Value::Bin(b) => {
            w.bin(b);
        }
        Value::Array(items) => {
            w.array(items.len() as u32);
            for x in items {
                encode(x, w);
            }
        }
        Value::Map(entries) => {
            w.map(entries.len() as u32);
            for (k, x) in entries {
                encode(k, w);
                encode(x, w);
            }
        }
    }
}

/// Pre-order paths of every node of `v` (a path is the child index at each level).
fn paths(v: &Value<'_>, at: &mut Vec<usize>, out: &mut Vec<Vec<usize>>) {
    out.push(at.clone());
    let children: Vec<&Value<'_>> = match v {
        Value::Array(items) => items.iter().collect(),
        Value::Map(entries) => entries.iter().flat_map(|(k, x)| [k, x]).collect(),
        _ => return,
    };
    for (i, c) in children.into_iter().enumerate() {
        at.push(i);
        paths(c, at, out);
        at.pop();
    }
}

fn node_mut<'v, 'a>(v: &'v mut Value<'a>, path: &[usize]) -> Option<&'v mut Value<'a>> {
    let Some((&i, rest)) = path.split_first() else {
        return Some(v);
    };
    let child = match v {
        Value::Array(items) => items.get_mut(i)?,
        Value::Map(entries) => {
            let (k, x) = entries.get_mut(i / 2)?;
            if i % 2 == 0 { k } else { x }
        }
        _ => return None,
    };
    node_mut(child, rest)
}

/// Strings a field of this frame might hold: its keys, camera names, dtypes, edges.
const STRINGS: [&str; 24] = [
    "state",
    "images",
    "prompt",
    "reset",
    "observe_only",
    "cam_high",
    "cam_left_wrist",
    "cam_low",
    "cam_right_wrist",
    "actions",
    "<f4",
    "<f8",
    ">f4",
    "|u1",
    "<u2",
    "<i8",
    "|b1",
    "<c8",
    "<f2",
    "<f999999999999",
    "",
    "__ndarray__",
    "__npgeneric__",
    "\u{0}",
];

/// A replacement node: another type, an edge value, a huge length that the bytes lack.
fn replacement<'a>(rng: &mut Rng, big: &'a [u8]) -> Value<'a> {
    match rng.below(12) {
        0 => Value::Nil,
        1 => Value::Bool(rng.chance(1, 2)),
        2 => Value::Int(*rng.pick(&[0, 1, -1, 3, 4, 9, 14, 224, i64::MAX, i64::MIN, 1 << 32])),
        3 => Value::UInt(u64::MAX),
        4 => Value::F64(*rng.pick(&[f64::NAN, f64::INFINITY, -0.0, 1e308, 0.5])),
        5 => Value::F32(f32::NAN),
        6 | 7 => Value::Str(STRINGS[rng.below(STRINGS.len())]),
        8 => Value::Bin(&big[..rng.below(big.len() + 1)]),
        9 => Value::Array(vec![Value::UInt(u64::from(u32::MAX)); 1 + rng.below(9)]),
        10 => Value::Map(vec![(Value::Bin(b"__ndarray__"), Value::Bool(true))]),
        _ => Value::Ext(1, &big[..4]),
    }
}

/// A change that keeps the frame's structure (a value at its edges, other pixels, a flag
/// flipped), so the case reaches the session; false where `node` has none.
fn gentle<'a>(node: &mut Value<'a>, rng: &mut Rng, big: &'a [u8]) -> bool {
    match node {
        Value::F64(f) => *f = *rng.pick(&[f64::NAN, f64::INFINITY, -1e9, 1e9, 3.2, -0.0]),
        Value::F32(f) => *f = *rng.pick(&[f32::NAN, f32::NEG_INFINITY, 1e30]),
        Value::Bool(b) => *b = !*b,
        Value::Bin(b) if b.len() <= big.len() && b.len() > 16 => {
            // Same length, other bytes: pixels, or the state's f32s as 0xA5A5A5A5.
            let at = rng.below(big.len() - b.len() + 1);
            *b = &big[at..at + b.len()];
        }
        Value::Str(s) if !STRINGS[..9].contains(s) => {
            *s = *rng.pick(&["pick", "stack", "", "put the part in the socket"]);
        }
        _ => return false,
    }
    true
}

/// One structural change at `path` of `tree`.
fn change<'a>(tree: &mut Value<'a>, path: &[usize], rng: &mut Rng, big: &'a [u8]) {
    let Some(node) = node_mut(tree, path) else {
        return;
    };
    match (rng.below(6), node) {
        (0, Value::Map(entries)) if !entries.is_empty() => {
            let i = rng.below(entries.len());
            if rng.chance(1, 2) {
                let e = entries[i].clone();
                entries.insert(i, e); // a key twice
            } else {
                entries.remove(i);
            }
        }
        (1, Value::Map(entries)) => {
            let key = Value::Str(STRINGS[rng.below(STRINGS.len())]);
            entries.push((key, replacement(rng, big)));
        }
        (0 | 1, Value::Array(items)) => {
            if rng.chance(1, 2) && !items.is_empty() {
                items.remove(rng.below(items.len()));
            } else {
                // A shape dimension or state value at its edges.
                items.push(Value::UInt(*rng.pick(&[
                    0,
                    1,
                    3,
                    4,
                    1 << 31,
                    1 << 40,
                    u64::MAX,
                ])));
            }
        }
        (2, node) => {
            // Deeper than the reader goes, or one level more.
            let levels = if rng.chance(1, 2) { MAX_DEPTH + 1 } else { 1 };
            let mut v = std::mem::replace(node, Value::Nil);
            for _ in 0..levels {
                v = Value::Array(vec![v]);
            }
            *node = v;
        }
        (_, node) => *node = replacement(rng, big),
    }
}

/// The field map of a msgpack frame: length headers as integers, float data as floats,
/// strings as text, other payloads as bytes (best effort: stops where the bytes stop).
fn walk(b: &[u8], pos: &mut usize, out: &mut Vec<Field>, budget: &mut usize) -> Option<()> {
    *budget = budget.checked_sub(1)?;
    let m = *b.get(*pos)?;
    let at = *pos;
    *pos += 1;
    let mut len_field = |w: usize, pos: &mut usize| -> Option<usize> {
        let bytes = b.get(*pos..*pos + w)?;
        out.push(Field::new(*pos, w, Kind::Int));
        *pos += w;
        Some(bytes.iter().fold(0usize, |a, x| a << 8 | usize::from(*x)))
    };
    let (payload, kind, items) = match m {
        0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, Kind::Bytes, 0),
        0x80..=0x8f => (0, Kind::Bytes, 2 * usize::from(m & 0x0f)),
        0x90..=0x9f => (0, Kind::Bytes, usize::from(m & 0x0f)),
        0xa0..=0xbf => (usize::from(m & 0x1f), Kind::Text, 0),
        0xc4 | 0xd9 => (
            len_field(1, pos)?,
            if m == 0xd9 { Kind::Text } else { Kind::Bytes },
            0,
        ),
        0xc5 | 0xda => (
            len_field(2, pos)?,
            if m == 0xda { Kind::Text } else { Kind::Bytes },
            0,
        ),
        0xc6 | 0xdb => (
            len_field(4, pos)?,
            if m == 0xdb { Kind::Text } else { Kind::Bytes },
            0,
        ),
        0xcc | 0xd0 => (1, Kind::Bytes, 0),
        0xcd | 0xd1 => (2, Kind::Bytes, 0),
        0xca | 0xce | 0xd2 => (4, Kind::Bytes, 0),
        0xcb | 0xcf | 0xd3 => (8, Kind::Bytes, 0),
        0xdc => (0, Kind::Bytes, len_field(2, pos)?),
        0xdd => (0, Kind::Bytes, len_field(4, pos)?),
        0xde => (0, Kind::Bytes, 2 * len_field(2, pos)?),
        0xdf => (0, Kind::Bytes, 2 * len_field(4, pos)?),
        _ => {
            out.push(Field::new(at, 1, Kind::Bytes)); // ext and the unused marker
            return None;
        }
    };
    if payload > 0 {
        b.get(*pos..pos.checked_add(payload)?)?;
        // Bin payloads whose length is a multiple of 4 may be float data (`<f4` state).
        let kind = if kind == Kind::Bytes && (0xc4..=0xc6).contains(&m) && payload % 4 == 0 {
            Kind::Floats
        } else {
            kind
        };
        out.push(Field::new(*pos, payload, kind));
        *pos += payload;
    }
    for _ in 0..items {
        walk(b, pos, out, budget)?;
    }
    Some(())
}

impl Target for Openpi {
    fn name(&self) -> &'static str {
        "openpi"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        let chw: &[usize] = &[3, SIDE, SIDE];
        let hwc: &[usize] = &[SIDE, SIDE, 3];
        let big: &[usize] = &[3, 9, 9];
        let all = [("cam_high", chw), ("cam_left_wrist", hwc), ("cam_low", big)];
        Ok(vec![
            observation(false, &all, &[], Some("pick")),
            observation(true, &all[..2], &[("observe_only", true)], None),
            observation(false, &all[..2], &[("reset", true)], Some("stack")),
            observation(
                true,
                &[("cam_left_wrist", big), ("cam_high", hwc)],
                &[("reset", true)],
                Some("pick"),
            ),
        ])
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        let mut out = Vec::new();
        let mut budget = msgpack::MAX_VALUES;
        let _ = walk(input, &mut 0, &mut out, &mut budget);
        out
    }

    fn mutate_structured(
        &self,
        input: &[u8],
        corpus: &[Vec<u8>],
        rng: &mut Rng,
    ) -> Option<Vec<u8>> {
        // A quarter of the structured cases start again from a seed (the corpus's first
        // entries): most corpus entries are frames the parse refused.
        let input = if rng.chance(1, 4) {
            corpus[rng.below(corpus.len().min(SEEDS))].as_slice()
        } else {
            input
        };
        let mut tree = msgpack::decode(input).ok()?;
        let big: Vec<u8> = (0..1u32 << 12)
            .map(|i| (i.wrapping_mul(0x9E37_79B9) >> 24) as u8)
            .collect();
        if rng.chance(1, 8) {
            // An entry of another frame's top-level map spliced into this one.
            let other = msgpack::decode(rng.pick(corpus).as_slice()).ok();
            if let (Some(Value::Map(src)), Value::Map(dst)) = (other, &mut tree)
                && !src.is_empty()
            {
                let e = src[rng.below(src.len())].clone();
                let mut w = Writer::default();
                dst.push(e);
                encode(&tree, &mut w);
                return Some(w.buf);
            }
        }
        for _ in 0..1 + rng.below(3) {
            let mut all = Vec::new();
            paths(&tree, &mut Vec::new(), &mut all);
            // Two in three changes keep the structure (tried at up to 8 nodes), so that
            // most structured cases reach the session rather than the parse's refusals.
            let keep = rng.chance(2, 3)
                && (0..8).any(|_| {
                    let path = rng.pick(&all).clone();
                    node_mut(&mut tree, &path).is_some_and(|n| gentle(n, rng, &big))
                });
            if !keep {
                let path = rng.pick(&all).clone();
                change(&mut tree, &path, rng, &big);
            }
        }
        let mut w = Writer::default();
        encode(&tree, &mut w);
        Some(w.buf)
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        self.now += 33_000_000;
        self.session.daemon().clock().set(self.now);
        let v = match msgpack::decode(input) {
            Ok(v) => v,
            Err(e) => return Outcome::at("0 msgpack refused", e.to_string()),
        };
        if let Err(e) = request::parse(&v, &self.map, 2) {
            return Outcome::at("1 observation refused", e.to_string());
        }
        let reply = match self.session.handle(input, self.now) {
            Ok(r) => r.to_vec(),
            Err(e) => return Outcome::at("2 not served", e.to_string()),
        };
        let o = Outcome::at("3 served", "");
        let Ok(answer) = msgpack::decode(&reply) else {
            return o.violated("the reply is not msgpack");
        };
        let Some(entries) = answer.as_map() else {
            return o.violated("the reply is not a map");
        };
        if !entries
            .iter()
            .any(|(k, _)| *k == Value::Str("server_timing"))
        {
            return o.violated("the reply has no server_timing");
        }
        let Some((_, actions)) = entries.iter().find(|(k, _)| *k == Value::Str("actions")) else {
            return Outcome::at("3 served", "context-only");
        };
        let chunk = NdArray::from_value(actions)
            .ok()
            .flatten()
            .and_then(|a| a.to_f32().ok());
        match chunk {
            None => o.violated("the actions are not a float array"),
            Some(c) if c.len() != HORIZON * STATE_DIM => o.violated(format!(
                "{} actions, {} expected",
                c.len(),
                HORIZON * STATE_DIM
            )),
            Some(c) if c.iter().any(|x| !x.is_finite()) => o.violated("a non-finite action"),
            Some(_) => Outcome::at("4 acted", ""),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_seed_is_acted_on_or_observed_and_reencodes_to_itself() {
        let mut t = Openpi::new().unwrap();
        assert_eq!(t.seeds().unwrap().len(), SEEDS);
        for s in t.seeds().unwrap() {
            let o = t.run(&s);
            assert!(
                o.depth.starts_with('3') || o.depth.starts_with('4'),
                "{o:?}"
            );
            let mut w = Writer::default();
            encode(&msgpack::decode(&s).unwrap(), &mut w);
            assert_eq!(w.buf, s);
            let f = t.fields(&s);
            assert!(
                f.iter().any(|f| f.kind == Kind::Floats),
                "the state's data is found"
            );
            assert!(f.iter().any(|f| f.kind == Kind::Text));
        }
        // A frame that lies about its length is refused at the decoder.
        assert_eq!(
            t.run(&[0xdd, 0xff, 0xff, 0xff, 0xff]).depth,
            "0 msgpack refused"
        );
    }
}
