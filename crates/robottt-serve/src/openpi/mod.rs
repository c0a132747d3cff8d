//! The openpi endpoint (docs/robots.md "openpi clients"; off unless `--openpi-listen`):
//! a plain websocket speaking exactly `openpi-client` 0.1.2's protocol, beside the
//! iceoryx2 robot. On connect one binary frame of `msgpack(metadata)`; then strictly one
//! binary `msgpack(observation)` in, one binary `msgpack(result)` out; an error is a text
//! frame with the reason, then close 1011; `GET /healthz` answers 200.
//!
//! Each connection is one [`request::Session`]: its own policy state (a copy of the
//! loaded policy: the engine keeps weights and state in one `Policy`), its own
//! [`crate::daemon::Daemon`] (the same validation, guard and MCAP logging as the
//! iceoryx2 path) and its own log files. [`server`] holds the sockets, [`image`] the
//! camera layouts and the resize.

pub mod image;
pub mod request;
pub mod server;
pub mod ws;

use std::collections::BTreeMap;
use std::net::SocketAddr;

use crate::engine::Shape;
use crate::error::{Error, Result};
use crate::msgpack::Writer;

/// Default concurrent openpi connections (each holds a copy of the policy).
pub const DEFAULT_MAX_CONNECTIONS: usize = 1;
/// The most concurrent openpi connections accepted in the config.
pub const MAX_CONNECTIONS: usize = 64;
/// Default largest websocket message, MiB (4 cameras of 3 × 1080 × 1920 are 24 MiB).
pub const DEFAULT_MAX_MESSAGE_MIB: usize = 64;
/// The largest `openpi_max_message_mib` accepted.
pub const MAX_MESSAGE_MIB: usize = 1024;
/// The ready pose of the bimanual YAM (docs/design.md §7: joints 1–6 at
/// (0, 1.047, 1.047, 0, 0, 0) rad, gripper open) sent as `reset_pose` unless configured.
pub const YAM_READY_POSE: [f64; 14] = [
    0.0, 1.047, 1.047, 0.0, 0.0, 0.0, 1.0, 0.0, 1.047, 1.047, 0.0, 0.0, 0.0, 1.0,
];

/// The endpoint's options (`--openpi-*`, `openpi_*` in the TOML file).
#[derive(Debug, Clone, PartialEq)]
pub struct OpenpiConfig {
    /// Where to listen (`--openpi-listen`; a bare port means 127.0.0.1).
    pub listen: SocketAddr,
    /// Concurrent connections served; one more is refused with HTTP 503.
    pub max_connections: usize,
    /// Largest websocket message (and frame), bytes.
    pub max_message_bytes: usize,
    /// openpi camera name → checkpoint camera name; empty: the checkpoint's own names.
    pub cameras: BTreeMap<String, String>,
    /// openpi camera names the client sends and this policy does not use.
    pub ignore_cameras: Vec<String>,
    /// `reset_pose` of the metadata (action layout, rad and gripper units); `None`: the
    /// YAM ready pose.
    pub reset_pose: Option<Vec<f64>>,
}

impl OpenpiConfig {
    /// Parses `--openpi-listen`: `HOST:PORT` (an IP address) or a bare `PORT` on 127.0.0.1.
    pub fn parse_listen(s: &str) -> Result<SocketAddr> {
        if let Ok(port) = s.parse::<u16>() {
            return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
        }
        let s2 = s.replacen("localhost:", "127.0.0.1:", 1);
        s2.parse().map_err(|_| {
            Error::Config(format!(
                "openpi_listen must be HOST:PORT with an IP address (e.g. 127.0.0.1:8000) or a \
                 port, got {s:?}"
            ))
        })
    }
}

/// Where each openpi camera goes: a checkpoint camera (by index) or nowhere (ignored).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraMap {
    /// (openpi name, checkpoint camera index or `None` = ignored), sorted by name.
    entries: Vec<(String, Option<usize>)>,
    /// The openpi name of each checkpoint camera, in checkpoint order.
    sources: Vec<String>,
}

impl CameraMap {
    /// Checks the configured map against the checkpoint's cameras: every checkpoint
    /// camera fed by exactly one openpi camera, every target a checkpoint camera, no name
    /// both mapped and ignored. An empty map is the identity on the checkpoint's names.
    pub fn new(
        cameras: &BTreeMap<String, String>,
        ignore: &[String],
        checkpoint: &[String],
    ) -> Result<Self> {
        let bad = |m: String| Error::Mismatch(format!("openpi_cameras: {m}"));
        let identity: BTreeMap<String, String>;
        let map = if cameras.is_empty() {
            identity = checkpoint.iter().map(|c| (c.clone(), c.clone())).collect();
            &identity
        } else {
            cameras
        };
        let mut sources: Vec<Option<String>> = vec![None; checkpoint.len()];
        let mut entries = Vec::new();
        for (from, to) in map {
            let i = checkpoint.iter().position(|c| c == to).ok_or_else(|| {
                bad(format!(
                    "{from:?} maps to {to:?}, which is not a camera of the policy ({checkpoint:?})"
                ))
            })?;
            if let Some(other) = &sources[i] {
                return Err(bad(format!(
                    "{other:?} and {from:?} both map to the policy's camera {to:?}"
                )));
            }
            sources[i] = Some(from.clone());
            entries.push((from.clone(), Some(i)));
        }
        for name in ignore {
            if map.contains_key(name) {
                return Err(bad(format!("{name:?} is both mapped and ignored")));
            }
            entries.push((name.clone(), None));
        }
        entries.sort();
        entries.dedup();
        let sources = sources
            .into_iter()
            .zip(checkpoint)
            .map(|(s, c)| s.ok_or_else(|| bad(format!("no openpi camera maps to {c:?}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { entries, sources })
    }

    /// `Some(Some(i))`: checkpoint camera `i`; `Some(None)`: ignored; `None`: unknown.
    pub fn lookup(&self, name: &str) -> Option<Option<usize>> {
        self.entries
            .binary_search_by(|(n, _)| n.as_str().cmp(name))
            .ok()
            .map(|k| self.entries[k].1)
    }

    /// The openpi name of each checkpoint camera, in checkpoint order.
    pub fn sources(&self) -> &[String] {
        &self.sources
    }

    /// Every openpi camera name taken (mapped or ignored), sorted.
    pub fn known(&self) -> Vec<&str> {
        self.entries.iter().map(|(n, _)| n.as_str()).collect()
    }

    /// `cam_high→cam0, cam_low (ignored)`, for the ready line.
    pub fn describe(&self, checkpoint: &[String]) -> String {
        self.entries
            .iter()
            .map(|(n, i)| match i {
                Some(i) => format!("{n}→{}", checkpoint[*i]),
                None => format!("{n} (ignored)"),
            })
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// What the metadata frame says about the server.
#[derive(Debug, Clone)]
pub struct ServerInfo {
    /// Robot name.
    pub robot: String,
    /// Control rate, Hz.
    pub fps: f64,
    /// `checkpoint` or `null`.
    pub policy: &'static str,
    /// The checkpoint's format version (`None` for the null policy).
    pub format_version: Option<u32>,
    /// The default instruction.
    pub instruction: String,
    /// Concurrent connections.
    pub max_connections: usize,
    /// The reset pose, action layout.
    pub reset_pose: Vec<f64>,
}

/// `msgpack(metadata)`, the first frame of every connection: a map with str keys, plain
/// msgpack (no arrays), as openpi's server sends its metadata dict.
pub fn metadata(info: &ServerInfo, shape: &Shape, map: &CameraMap) -> Vec<u8> {
    let mut w = Writer::default();
    w.map(15);
    w.str("server").str("robottt-serve");
    w.str("server_version").str(env!("CARGO_PKG_VERSION"));
    w.str("policy").str(info.policy);
    w.str("robot").str(&info.robot);
    w.str("fps").f64(info.fps);
    w.str("state_dim").uint(u64::from(shape.spec.state_dim));
    w.str("action_dim").uint(shape.action_dim as u64);
    w.str("action_horizon").uint(shape.horizon as u64);
    w.str("image_size")
        .array(2)
        .uint(u64::from(shape.spec.height))
        .uint(u64::from(shape.spec.width));
    w.str("camera_names").array(map.sources().len() as u32);
    for s in map.sources() {
        w.str(s);
    }
    w.str("checkpoint_camera_names")
        .array(shape.camera_names.len() as u32);
    for s in &shape.camera_names {
        w.str(s);
    }
    w.str("format_version");
    match info.format_version {
        Some(v) => w.uint(u64::from(v)),
        None => w.nil(),
    };
    w.str("instruction").str(&info.instruction);
    w.str("max_connections").uint(info.max_connections as u64);
    w.str("reset_pose").array(info.reset_pose.len() as u32);
    for v in &info.reset_pose {
        w.f64(*v);
    }
    w.buf
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgpack::{Value, decode};

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn a_camera_map_covers_the_policy_exactly() {
        let ckpt = names(&["cam0", "cam1"]);
        let map: BTreeMap<String, String> = [("cam_high", "cam1"), ("cam_left_wrist", "cam0")]
            .into_iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect();
        let m = CameraMap::new(&map, &names(&["cam_low"]), &ckpt).unwrap();
        assert_eq!(m.sources(), names(&["cam_left_wrist", "cam_high"]));
        assert_eq!(m.lookup("cam_high"), Some(Some(1)));
        assert_eq!(m.lookup("cam_low"), Some(None));
        assert_eq!(m.lookup("cam_right_wrist"), None);
        let id = CameraMap::new(&BTreeMap::new(), &[], &ckpt).unwrap();
        assert_eq!(id.sources(), ckpt);

        let err = |map: &[(&str, &str)], ignore: &[&str]| {
            let map = map
                .iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect();
            CameraMap::new(&map, &names(ignore), &ckpt)
                .unwrap_err()
                .to_string()
        };
        assert!(err(&[("a", "cam0")], &[]).contains("no openpi camera maps to \"cam1\""));
        assert!(err(&[("a", "cam0"), ("b", "cam0")], &[]).contains("both map"));
        assert!(err(&[("a", "cam7")], &[]).contains("not a camera of the policy"));
        assert!(err(&[("a", "cam0"), ("b", "cam1")], &["a"]).contains("mapped and ignored"));
    }

    #[test]
    fn listen_addresses_default_to_loopback() {
        let p = OpenpiConfig::parse_listen;
        assert_eq!(p("8000").unwrap().to_string(), "127.0.0.1:8000");
        assert_eq!(p("localhost:9").unwrap().to_string(), "127.0.0.1:9");
        assert_eq!(p("0.0.0.0:1").unwrap().to_string(), "0.0.0.0:1");
        assert!(p("host:80").is_err());
    }

    #[test]
    fn the_metadata_frame_is_a_str_keyed_map() {
        let shape = Shape {
            spec: robot_io::payload::ObservationSpec {
                state_dim: 14,
                n_cams: 1,
                height: 24,
                width: 32,
            },
            horizon: 8,
            action_dim: 14,
            camera_names: names(&["cam0"]),
        };
        let map: BTreeMap<String, String> = [("cam_high".to_string(), "cam0".to_string())].into();
        let m = CameraMap::new(&map, &[], &shape.camera_names).unwrap();
        let info = ServerInfo {
            robot: "r".into(),
            fps: 50.0,
            policy: "checkpoint",
            format_version: Some(1),
            instruction: "go".into(),
            max_connections: 1,
            reset_pose: YAM_READY_POSE.to_vec(),
        };
        let bytes = metadata(&info, &shape, &m);
        let v = decode(&bytes).unwrap();
        let get = |k: &str| {
            v.as_map()
                .unwrap()
                .iter()
                .find(|(key, _)| *key == Value::Str(k))
                .map(|(_, v)| v.clone())
                .unwrap()
        };
        assert_eq!(get("fps"), Value::F64(50.0));
        assert_eq!(get("action_horizon"), Value::Int(8));
        assert_eq!(
            get("camera_names"),
            Value::Array(vec![Value::Str("cam_high")])
        );
        assert_eq!(get("format_version"), Value::Int(1));
        match get("reset_pose") {
            Value::Array(a) => assert_eq!(a.len(), 14),
            other => panic!("{other:?}"),
        }
    }
}
