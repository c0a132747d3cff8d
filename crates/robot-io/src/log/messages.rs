//! Encoding of every channel and of the metadata record: the one place the codec lives.

use std::collections::BTreeMap;

use super::limits::{
    MAX_CAMERA_NAME, MAX_CAMERAS, MAX_DIM, MAX_FILE_NAME, MAX_HORIZON, MAX_IMAGE_SIDE, MAX_STRING,
};
use super::proto::{self, Encoder, Fields};
use super::{Continuation, EpisodeMeta, FORMAT_VERSION, Outcome, Source, StepFlags};
use crate::error::{Error, Result};

/// Message and schema encoding of every channel.
pub(crate) const ENCODING: &str = "protobuf";

/// The kinds of channel in an episode log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    State,
    Camera,
    ActionChunk,
    ActionApplied,
    Step,
    Latency,
}

impl Kind {
    /// Schema name of the channel kind.
    pub(crate) fn schema_name(self) -> &'static str {
        match self {
            Kind::State | Kind::ActionApplied => "robottt.JointVector",
            Kind::Camera => "foxglove.RawImage",
            Kind::ActionChunk => "robottt.ActionChunk",
            Kind::Step => "robottt.Step",
            Kind::Latency => "robottt.Latency",
        }
    }

    /// Serialized `FileDescriptorSet` of the channel kind's schema.
    pub(crate) fn schema_data(self) -> Vec<u8> {
        match self {
            Kind::State | Kind::ActionApplied => {
                proto::descriptor_set(&[&proto::JOINT_VECTOR_PROTO])
            }
            Kind::Camera => {
                proto::descriptor_set(&[&proto::TIMESTAMP_PROTO, &proto::RAW_IMAGE_PROTO])
            }
            Kind::ActionChunk => proto::descriptor_set(&[&proto::ACTION_CHUNK_PROTO]),
            Kind::Step => proto::descriptor_set(&[&proto::STEP_PROTO]),
            Kind::Latency => proto::descriptor_set(&[&proto::LATENCY_PROTO]),
        }
    }
}

// ---- metadata ----------------------------------------------------------------------------

fn check_len(what: &'static str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(Error::Limit {
            what,
            value: value as u64,
            max: max as u64,
        });
    }
    Ok(())
}

/// Checks a metadata record against the format's bounds (writer and reader alike).
pub(crate) fn validate_meta(m: &EpisodeMeta) -> Result<()> {
    check_len("robot name length", m.robot.len(), MAX_STRING)?;
    check_len("task name length", m.task.len(), MAX_STRING)?;
    check_len("instruction length", m.instruction.len(), MAX_STRING)?;
    check_len("camera count", m.camera_names.len(), MAX_CAMERAS)?;
    check_len("image width", m.image_width as usize, MAX_IMAGE_SIDE)?;
    check_len("image height", m.image_height as usize, MAX_IMAGE_SIDE)?;
    check_len("state_dim", m.state_dim as usize, MAX_DIM)?;
    check_len("action_dim", m.action_dim as usize, MAX_DIM)?;
    check_len("action_horizon", m.action_horizon as usize, MAX_HORIZON)?;
    if let Some(c) = &m.continues {
        check_len("continues_file length", c.file.len(), MAX_FILE_NAME)?;
        if c.file.is_empty() || c.file.contains('/') {
            return Err(Error::Metadata(format!(
                "continues_file {:?} must be a file name in the log's folder",
                c.file
            )));
        }
    }
    if !(m.fps.is_finite() && m.fps > 0.0) {
        return Err(Error::Metadata(format!(
            "fps must be a positive number, got {}",
            m.fps
        )));
    }
    if !m.camera_names.is_empty() && (m.image_width == 0 || m.image_height == 0) {
        return Err(Error::Metadata(format!(
            "image size {}x{} must be positive when there are cameras",
            m.image_width, m.image_height
        )));
    }
    for (i, name) in m.camera_names.iter().enumerate() {
        check_len("camera name length", name.len(), MAX_CAMERA_NAME)?;
        let ok = !name.is_empty()
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if !ok {
            return Err(Error::Metadata(format!(
                "camera name {name:?} must be non-empty ASCII letters, digits, '_' or '-'"
            )));
        }
        if m.camera_names[..i].contains(name) {
            return Err(Error::Metadata(format!(
                "camera name {name:?} appears twice"
            )));
        }
    }
    Ok(())
}

/// The `robottt.episode` record; with `outcome` (and steps written) for the closing one.
pub(crate) fn meta_to_map(
    m: &EpisodeMeta,
    outcome: Option<(&Outcome, u64)>,
) -> Result<BTreeMap<String, String>> {
    let mut map = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        map.insert(k.to_owned(), v);
    };
    put("format_version", FORMAT_VERSION.to_string());
    put("robot", m.robot.clone());
    put("task", m.task.clone());
    put("instruction", m.instruction.clone());
    put("seed", m.seed.to_string());
    // `Display` of f64 is the shortest string that parses back to the same value.
    put("fps", m.fps.to_string());
    put(
        "camera_names",
        serde_json::to_string(&m.camera_names)
            .map_err(|e| Error::Metadata(format!("camera_names: {e}")))?,
    );
    put("image_height", m.image_height.to_string());
    put("image_width", m.image_width.to_string());
    put("state_dim", m.state_dim.to_string());
    put("action_dim", m.action_dim.to_string());
    put("action_horizon", m.action_horizon.to_string());
    if let Some(c) = &m.continues {
        put("continues_file", c.file.clone());
        put("continues_from_step", c.from_step.to_string());
    }
    match outcome {
        None => put("complete", "false".into()),
        Some((o, steps)) => {
            put("complete", "true".into());
            put(
                "success",
                match o.success {
                    Some(true) => "true",
                    Some(false) => "false",
                    None => "unknown",
                }
                .into(),
            );
            put("stages_completed", o.stages_completed.to_string());
            put("steps", steps.to_string());
        }
    }
    Ok(map)
}

fn get<'a>(map: &'a BTreeMap<String, String>, key: &str) -> Result<&'a str> {
    map.get(key)
        .map(String::as_str)
        .ok_or_else(|| Error::Metadata(format!("missing key {key:?}")))
}

fn parse<T: std::str::FromStr>(map: &BTreeMap<String, String>, key: &str) -> Result<T> {
    let s = get(map, key)?;
    s.parse()
        .map_err(|_| Error::Metadata(format!("key {key:?}: cannot parse {s:?}")))
}

/// Parses and validates a `robottt.episode` record (checks `format_version` first).
pub(crate) fn meta_from_map(map: &BTreeMap<String, String>) -> Result<EpisodeMeta> {
    let version: u32 = parse(map, "format_version")?;
    if version == 0 || version > FORMAT_VERSION {
        return Err(Error::UnsupportedVersion {
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    let names = get(map, "camera_names")?;
    check_len(
        "camera_names length",
        names.len(),
        MAX_CAMERAS * (MAX_CAMERA_NAME + 8) + 2,
    )?;
    let camera_names: Vec<String> = serde_json::from_str(names)
        .map_err(|e| Error::Metadata(format!("key \"camera_names\": {e}")))?;
    let meta = EpisodeMeta {
        robot: get(map, "robot")?.to_owned(),
        task: get(map, "task")?.to_owned(),
        instruction: get(map, "instruction")?.to_owned(),
        seed: parse(map, "seed")?,
        fps: parse(map, "fps")?,
        camera_names,
        image_height: parse(map, "image_height")?,
        image_width: parse(map, "image_width")?,
        state_dim: parse(map, "state_dim")?,
        action_dim: parse(map, "action_dim")?,
        action_horizon: parse(map, "action_horizon")?,
        continues: match map.get("continues_file") {
            None => None,
            Some(file) => Some(Continuation {
                file: file.clone(),
                from_step: parse(map, "continues_from_step")?,
            }),
        },
    };
    validate_meta(&meta)?;
    Ok(meta)
}

/// The outcome of a closing `robottt.episode` record (`complete = true`), with the step
/// count it claims; `None` for the opening record.
pub(crate) fn outcome_from_map(map: &BTreeMap<String, String>) -> Result<Option<(Outcome, u64)>> {
    match get(map, "complete")? {
        "false" => Ok(None),
        "true" => {
            let success = match get(map, "success")? {
                "true" => Some(true),
                "false" => Some(false),
                "unknown" => None,
                s => {
                    return Err(Error::Metadata(format!(
                        "key \"success\": {s:?} is not true/false/unknown"
                    )));
                }
            };
            Ok(Some((
                Outcome {
                    success,
                    stages_completed: parse(map, "stages_completed")?,
                },
                parse(map, "steps")?,
            )))
        }
        s => Err(Error::Metadata(format!(
            "key \"complete\": {s:?} is not true/false"
        ))),
    }
}

// ---- channels ----------------------------------------------------------------------------

/// `robottt.JointVector { repeated float position = 1; }`.
pub(crate) fn encode_joint_vector(v: &[f32]) -> Vec<u8> {
    let mut e = Encoder::with_capacity(4 * v.len() + 4);
    e.packed_f32(1, v);
    e.into_bytes()
}

/// Decodes a JointVector of exactly `dim` values.
pub(crate) fn decode_joint_vector(buf: &[u8], dim: usize, what: &'static str) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(dim);
    for f in Fields::new(buf) {
        let (n, v) = f?;
        if n == 1 {
            v.extend_packed_f32(what, &mut out, dim)?;
        }
    }
    if out.len() != dim {
        return Err(Error::Decode(format!(
            "{what}: {} values, expected {dim}",
            out.len()
        )));
    }
    Ok(out)
}

/// `foxglove.RawImage` with encoding `rgb8`; `timestamp` from `stamp_ns`.
pub(crate) fn encode_image(
    stamp_ns: u64,
    frame_id: &str,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> Vec<u8> {
    let mut ts = Encoder::default();
    ts.int(1, (stamp_ns / 1_000_000_000) as i64);
    ts.int(2, (stamp_ns % 1_000_000_000) as i64);
    let mut e = Encoder::with_capacity(rgb.len() + 64);
    e.message(1, &ts);
    e.bytes(7, frame_id.as_bytes());
    e.fixed32(2, width);
    e.fixed32(3, height);
    e.bytes(4, b"rgb8");
    e.fixed32(5, width.saturating_mul(3));
    e.bytes(6, rgb);
    e.into_bytes()
}

/// Decodes a RawImage that must be rgb8 of `width × height`, appending its pixels to `out`.
pub(crate) fn decode_image(buf: &[u8], width: u32, height: u32, out: &mut Vec<u8>) -> Result<()> {
    let (mut w, mut h, mut step) = (0u32, 0u32, 0u32);
    let mut encoding = "";
    let mut data: &[u8] = &[];
    for f in Fields::new(buf) {
        let (n, v) = f?;
        match n {
            2 => w = v.as_fixed32("RawImage.width")?,
            3 => h = v.as_fixed32("RawImage.height")?,
            4 => encoding = v.as_str("RawImage.encoding")?,
            5 => step = v.as_fixed32("RawImage.step")?,
            6 => data = v.as_bytes("RawImage.data")?,
            _ => {}
        }
    }
    if encoding != "rgb8" {
        return Err(Error::Decode(format!(
            "image encoding {encoding:?}, expected \"rgb8\""
        )));
    }
    if (w, h) != (width, height) {
        return Err(Error::Decode(format!(
            "image is {w}x{h}, the episode's cameras are {width}x{height}"
        )));
    }
    let row = u64::from(w) * 3;
    if u64::from(step) != row {
        return Err(Error::Decode(format!(
            "image step {step}, expected {row} (rgb8, no padding)"
        )));
    }
    if data.len() as u64 != row * u64::from(h) {
        return Err(Error::Decode(format!(
            "image data is {} bytes, expected {}",
            data.len(),
            row * u64::from(h)
        )));
    }
    out.extend_from_slice(data);
    Ok(())
}

/// `robottt.ActionChunk { uint32 horizon = 1; uint32 action_dim = 2; repeated float data = 3; }`.
pub(crate) fn encode_chunk(horizon: u32, action_dim: u32, data: &[f32]) -> Vec<u8> {
    let mut e = Encoder::with_capacity(4 * data.len() + 16);
    e.uint(1, u64::from(horizon));
    e.uint(2, u64::from(action_dim));
    e.packed_f32(3, data);
    e.into_bytes()
}

/// Decodes an ActionChunk that must be `horizon × action_dim`.
pub(crate) fn decode_chunk(buf: &[u8], horizon: u32, action_dim: u32) -> Result<Vec<f32>> {
    let (mut h, mut a) = (0u32, 0u32);
    let total = horizon as usize * action_dim as usize;
    let mut data = Vec::with_capacity(total);
    for f in Fields::new(buf) {
        let (n, v) = f?;
        match n {
            1 => h = v.as_u32("ActionChunk.horizon")?,
            2 => a = v.as_u32("ActionChunk.action_dim")?,
            3 => v.extend_packed_f32("ActionChunk.data length", &mut data, total)?,
            _ => {}
        }
    }
    if (h, a) != (horizon, action_dim) {
        return Err(Error::Decode(format!(
            "action chunk is {h}x{a}, the episode's is {horizon}x{action_dim}"
        )));
    }
    if data.len() != total {
        return Err(Error::Decode(format!(
            "action chunk has {} values, expected {total}",
            data.len()
        )));
    }
    Ok(data)
}

/// What the `/step` message carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct StepMsg {
    pub index: u64,
    pub flags: StepFlags,
    pub source: Source,
    pub stage: i32,
}

/// `robottt.Step`.
pub(crate) fn encode_step(s: &StepMsg) -> Vec<u8> {
    let mut e = Encoder::with_capacity(24);
    e.uint(1, s.index);
    e.uint(2, u64::from(s.flags.is_first));
    e.uint(3, u64::from(s.flags.context_only));
    e.uint(4, u64::from(s.flags.supervise));
    e.uint(5, u64::from(s.source.code()));
    e.int(6, i64::from(s.stage));
    e.into_bytes()
}

/// Decodes a `robottt.Step`.
pub(crate) fn decode_step(buf: &[u8]) -> Result<StepMsg> {
    let mut s = StepMsg {
        index: 0,
        flags: StepFlags::default(),
        source: Source::Expert,
        stage: 0,
    };
    for f in Fields::new(buf) {
        let (n, v) = f?;
        match n {
            1 => s.index = v.as_u64("Step.index")?,
            2 => s.flags.is_first = v.as_bool("Step.is_first")?,
            3 => s.flags.context_only = v.as_bool("Step.context_only")?,
            4 => s.flags.supervise = v.as_bool("Step.supervise")?,
            5 => {
                let c = v.as_u64("Step.source")?;
                s.source = Source::from_code(c)
                    .ok_or_else(|| Error::Decode(format!("Step.source: unknown code {c}")))?;
            }
            6 => s.stage = v.as_i32("Step.stage")?,
            _ => {}
        }
    }
    Ok(s)
}

/// `robottt.Latency { uint64 latency_ns = 1; }`.
pub(crate) fn encode_latency(ns: u64) -> Vec<u8> {
    let mut e = Encoder::with_capacity(12);
    e.uint(1, ns);
    e.into_bytes()
}

/// Decodes a `robottt.Latency`.
pub(crate) fn decode_latency(buf: &[u8]) -> Result<u64> {
    let mut ns = 0;
    for f in Fields::new(buf) {
        let (n, v) = f?;
        if n == 1 {
            ns = v.as_u64("Latency.latency_ns")?;
        }
    }
    Ok(ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> EpisodeMeta {
        EpisodeMeta {
            robot: "yam-bimanual".into(),
            task: "reach-cued".into(),
            instruction: "touch the cue — then wait".into(),
            seed: u64::MAX,
            fps: 29.97,
            camera_names: vec!["top".into(), "left_wrist".into()],
            image_height: 48,
            image_width: 64,
            state_dim: 14,
            action_dim: 14,
            action_horizon: 16,
            continues: None,
        }
    }

    #[test]
    fn metadata_round_trips_and_checks_version() {
        let m = meta();
        let map = meta_to_map(&m, None).unwrap();
        assert_eq!(meta_from_map(&map).unwrap(), m);
        assert_eq!(outcome_from_map(&map).unwrap(), None);
        let o = Outcome {
            success: Some(false),
            stages_completed: 2,
        };
        let map2 = meta_to_map(&m, Some((&o, 77))).unwrap();
        assert_eq!(outcome_from_map(&map2).unwrap(), Some((o, 77)));
        let mut bad = map.clone();
        bad.insert("format_version".into(), "2".into());
        assert!(matches!(
            meta_from_map(&bad),
            Err(Error::UnsupportedVersion { found: 2, .. })
        ));
        let mut bad = map.clone();
        bad.insert("state_dim".into(), "100000".into());
        assert!(matches!(
            meta_from_map(&bad),
            Err(Error::Limit {
                what: "state_dim",
                ..
            })
        ));
        let mut bad = map;
        bad.remove("fps");
        assert!(matches!(meta_from_map(&bad), Err(Error::Metadata(s)) if s.contains("fps")));
    }

    #[test]
    fn a_continuation_round_trips_and_must_name_a_file_of_the_folder() {
        let mut m = meta();
        m.continues = Some(Continuation {
            file: "r-1-2-ep00000.mcap".into(),
            from_step: 35,
        });
        let map = meta_to_map(&m, None).unwrap();
        assert_eq!(map["continues_from_step"], "35");
        assert_eq!(meta_from_map(&map).unwrap(), m);
        assert!(
            !meta_to_map(&meta(), None)
                .unwrap()
                .contains_key("continues_file")
        );
        let mut bad = map.clone();
        bad.insert("continues_file".into(), "../etc/passwd".into());
        assert!(
            meta_from_map(&bad)
                .unwrap_err()
                .to_string()
                .contains("continues_file")
        );
        let mut bad = map;
        bad.remove("continues_from_step");
        assert!(meta_from_map(&bad).is_err());
    }

    #[test]
    fn camera_names_are_checked() {
        let mut m = meta();
        m.camera_names = vec!["top".into(), "top".into()];
        assert!(validate_meta(&m).is_err());
        m.camera_names = vec!["a/b".into()];
        assert!(validate_meta(&m).is_err());
    }

    #[test]
    fn channels_round_trip_bit_exact() {
        let v = [0.1f32, -3.5, f32::NAN, 1e-40, f32::INFINITY];
        let got = decode_joint_vector(&encode_joint_vector(&v), 5, "state").unwrap();
        assert_eq!(
            got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            v.map(f32::to_bits)
        );
        assert!(decode_joint_vector(&encode_joint_vector(&v), 4, "state").is_err());
        assert!(decode_joint_vector(&encode_joint_vector(&v), 6, "state").is_err());

        let rgb: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8).collect();
        let mut out = vec![9u8];
        decode_image(
            &encode_image(1_500_000_000, "top", 3, 2, &rgb),
            3,
            2,
            &mut out,
        )
        .unwrap();
        assert_eq!(&out[1..], &rgb[..]);
        assert!(decode_image(&encode_image(0, "top", 3, 2, &rgb), 2, 3, &mut out).is_err());
        assert!(decode_image(&encode_image(0, "top", 3, 2, &rgb[1..]), 3, 2, &mut out).is_err());

        let chunk: Vec<f32> = (0..6).map(|i| i as f32 * 0.25).collect();
        assert_eq!(
            decode_chunk(&encode_chunk(3, 2, &chunk), 3, 2).unwrap(),
            chunk
        );
        assert!(decode_chunk(&encode_chunk(2, 3, &chunk), 3, 2).is_err());

        for source in Source::ALL {
            let s = StepMsg {
                index: 123_456,
                flags: StepFlags {
                    is_first: true,
                    context_only: false,
                    supervise: true,
                },
                source,
                stage: -7,
            };
            assert_eq!(decode_step(&encode_step(&s)).unwrap(), s);
        }
        assert_eq!(
            decode_latency(&encode_latency(12_345_678)).unwrap(),
            12_345_678
        );
    }
}
