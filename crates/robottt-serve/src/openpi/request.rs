//! One openpi connection's episode (docs/robots.md "openpi clients"): an observation
//! frame in the ALOHA convention (`state`, `images` by camera name, `prompt`, and the
//! `reset` / `observe_only` keys) decoded and checked, turned into the iceoryx2 path's
//! header and payload, served by the connection's own [`Daemon`] (validation, policy
//! step, guard, MCAP log), and answered with `{"actions", "policy_timing",
//! "server_timing"}`.

use std::sync::Arc;

use robot_io::clock::Clock;
use robot_io::payload::{
    ActionHeader, FLAG_CONTEXT_ONLY, FLAG_IS_FIRST, ObservationHeader, Reason, STATUS_OK,
};

use super::CameraMap;
use super::image::ImageIn;
use crate::daemon::Daemon;
use crate::engine::Images;
use crate::error::{Error, Result};
use crate::msgpack::{self, NdArray, Value, Writer};
use crate::stats::LatencyWindow;

/// The longest prompt accepted, bytes (the policy reads at most `max_lang_tokens`).
pub const MAX_PROMPT_BYTES: usize = 4096;

/// The keys an observation may have.
pub const KEYS: [&str; 5] = ["state", "images", "prompt", "reset", "observe_only"];

fn bad(m: String) -> Error {
    Error::Request(m)
}

/// An observation frame, decoded (images borrowed from the frame).
#[derive(Debug, Default)]
pub struct Obs<'f> {
    /// `state`, as f32.
    pub state: Option<Vec<f32>>,
    /// Per checkpoint camera, its image.
    pub images: Vec<Option<ImageIn<'f>>>,
    /// `prompt`.
    pub prompt: Option<&'f str>,
    /// `reset`: a new episode starts with this observation.
    pub reset: bool,
    /// `observe_only`: advance the state, return no action.
    pub observe_only: bool,
}

fn flag(v: &Value<'_>, key: &str) -> Result<bool> {
    match msgpack::scalar(v) {
        Value::Bool(b) => Ok(*b),
        other => Err(bad(format!("{key} must be a bool, got {}", other.kind()))),
    }
}

fn state(v: &Value<'_>) -> Result<Vec<f32>> {
    let err = |m: String| bad(format!("state: {m}"));
    if let Value::Array(items) = v {
        return items
            .iter()
            .map(|x| {
                x.as_f64()
                    .map(|f| f as f32)
                    .ok_or_else(|| err(format!("a list of numbers holds a {}", x.kind())))
            })
            .collect();
    }
    let a = NdArray::from_value(v)
        .map_err(err)?
        .ok_or_else(|| err(format!("a {}, not a float array", v.kind())))?;
    if a.shape.len() != 1 {
        return Err(err(format!("shape {:?}, a 1-D array is needed", a.shape)));
    }
    a.to_f32().map_err(err)
}

fn images<'f>(v: &Value<'f>, map: &CameraMap, out: &mut [Option<ImageIn<'f>>]) -> Result<()> {
    let entries = v.as_map().ok_or_else(|| {
        bad(format!(
            "images is a {}, not a map of camera name → image",
            v.kind()
        ))
    })?;
    for (k, img) in entries {
        let Value::Str(name) = k else {
            return Err(bad(format!(
                "images: a camera name is a {}, not str",
                k.kind()
            )));
        };
        let slot = match map.lookup(name) {
            Some(Some(i)) => i,
            Some(None) => continue,
            None => {
                return Err(bad(format!(
                    "unknown camera {name:?}; this server takes {:?} (openpi_cameras, \
                     openpi_ignore_cameras)",
                    map.known()
                )));
            }
        };
        let err = |m: String| bad(format!("images.{name}: {m}"));
        let a = NdArray::from_value(img)
            .map_err(err)?
            .ok_or_else(|| err(format!("a {}, not a uint8 array", img.kind())))?;
        if (a.dtype.kind, a.dtype.size) != (b'u', 1) {
            return Err(err(format!("{}, uint8 is needed", a.dtype.name())));
        }
        if out[slot].is_some() {
            return Err(err("sent twice".into()));
        }
        out[slot] = Some(ImageIn::new(a.data, &a.shape).map_err(err)?);
    }
    Ok(())
}

/// Decodes an observation map; `n_cams` is the checkpoint's camera count.
pub fn parse<'f>(v: &Value<'f>, map: &CameraMap, n_cams: usize) -> Result<Obs<'f>> {
    let entries = v.as_map().ok_or_else(|| {
        bad(format!(
            "the frame holds a {}, not an observation map",
            v.kind()
        ))
    })?;
    let mut obs = Obs {
        images: vec![None; n_cams],
        ..Obs::default()
    };
    let mut seen = [false; KEYS.len()];
    for (k, v) in entries {
        let Value::Str(key) = k else {
            return Err(bad(format!("a key is a {}, not str", k.kind())));
        };
        let Some(i) = KEYS.iter().position(|x| x == key) else {
            return Err(bad(format!(
                "unknown key {key:?}; an observation has {KEYS:?} (the ALOHA convention)"
            )));
        };
        if std::mem::replace(&mut seen[i], true) {
            return Err(bad(format!("key {key:?} appears twice")));
        }
        match i {
            0 => obs.state = Some(state(v)?),
            1 => images(v, map, &mut obs.images)?,
            2 => match msgpack::scalar(v) {
                Value::Str(s) if s.len() <= MAX_PROMPT_BYTES => obs.prompt = Some(s),
                Value::Str(s) => {
                    return Err(bad(format!(
                        "prompt of {} bytes (at most {MAX_PROMPT_BYTES})",
                        s.len()
                    )));
                }
                other => return Err(bad(format!("prompt is a {}, not str", other.kind()))),
            },
            3 => obs.reset = flag(v, "reset")?,
            _ => obs.observe_only = flag(v, "observe_only")?,
        }
    }
    Ok(obs)
}

/// Each camera's `h × w` HWC image: the frame's own bytes where `images` holds it so,
/// else its converted copy in `payload` (`[n_cams, h, w, 3]`), into `out`.
fn cameras<'s>(
    images: &[Option<ImageIn<'s>>],
    payload: &'s [u8],
    h: usize,
    w: usize,
    out: &mut [&'s [u8]],
) {
    let len = h * w * 3;
    for (i, (o, img)) in out.iter_mut().zip(images).enumerate() {
        *o = match img {
            Some(img) if img.is_hwc(h, w) => img.data,
            _ => &payload[i * len..(i + 1) * len],
        };
    }
}

/// One connection's episode state and buffers.
pub struct Session<C: Clock> {
    daemon: Daemon<C>,
    map: Arc<CameraMap>,
    default_instruction: String,
    payload: Vec<u8>,
    scratch: Vec<f64>,
    chunk: Vec<f32>,
    reply: Writer,
    seq: u64,
    next_first: bool,
    prev_written: Option<(u64, u64)>,
    totals: LatencyWindow,
}

impl<C: Clock> Session<C> {
    /// A session whose first observation starts an episode.
    pub fn new(daemon: Daemon<C>, map: Arc<CameraMap>, default_instruction: String) -> Self {
        let spec = daemon.shape().spec;
        Self {
            payload: vec![0; spec.payload_len()],
            daemon,
            map,
            default_instruction,
            scratch: Vec::new(),
            chunk: Vec::new(),
            reply: Writer::default(),
            seq: 0,
            next_first: true,
            prev_written: None,
            totals: LatencyWindow::default(),
        }
    }

    /// The connection's daemon (counters, episode, log).
    pub fn daemon(&mut self) -> &mut Daemon<C> {
        &mut self.daemon
    }

    /// Frame in → reply written of the last `n` requests: p50, p99, ns.
    pub fn server_quantiles(&mut self) -> Option<[u64; 2]> {
        self.totals.quantiles([0.5, 0.99])
    }

    /// Records the time from the frame's arrival to its reply written, ns, wall and the
    /// thread's CPU (sent as `server_timing.prev_total_ms` and `prev_cpu_ms` with the next
    /// reply).
    pub fn written(&mut self, total_ns: u64, cpu_ns: u64) {
        self.prev_written = Some((total_ns, cpu_ns));
        self.totals.push(total_ns);
    }

    /// Finishes the connection's log.
    pub fn finish(self) -> Result<()> {
        self.daemon.shutdown()
    }

    /// Serves one observation frame that arrived at `t_in` (ns on the daemon's clock):
    /// the reply frame, or why the observation cannot be served (the state is then as
    /// before unless the policy itself failed).
    pub fn handle(&mut self, frame: &[u8], t_in: u64) -> Result<&[u8]> {
        let v = msgpack::decode(frame)?;
        let (spec, horizon, action_dim) = {
            let s = self.daemon.shape();
            (s.spec, s.horizon, s.action_dim)
        };
        let obs = parse(&v, &self.map, spec.n_cams as usize)?;
        let state = match obs.state {
            Some(s) => {
                if s.len() != spec.state_dim as usize {
                    return Err(bad(format!(
                        "state has {} values, the policy takes {}",
                        s.len(),
                        spec.state_dim
                    )));
                }
                if !obs.observe_only
                    && let Some(i) = s.iter().position(|v| !v.is_finite())
                {
                    return Err(bad(format!("state[{i}] is {}: not finite", s[i])));
                }
                s
            }
            None if obs.observe_only => Vec::new(),
            None => {
                return Err(bad(format!(
                    "no state ({} values; only an observe_only observation may leave it out)",
                    spec.state_dim
                )));
            }
        };
        self.convert_images(&obs.images)?;
        let instruction = obs.prompt.unwrap_or(&self.default_instruction);
        if !obs.reset && !self.next_first && instruction != self.daemon.instruction() {
            return Err(bad(format!(
                "the prompt changed within an episode ({:?}, now {instruction:?}); send \
                 \"reset\": true with the new prompt",
                self.daemon.instruction()
            )));
        }
        if obs.reset {
            self.daemon.reset(None)?;
            self.next_first = true;
        }
        if self.next_first {
            self.daemon.set_instruction(instruction);
        }
        let mut header = ObservationHeader::new(self.seq + 1, t_in, &state, &spec)
            .map_err(|r| bad(format!("state: {}", r.name())))?;
        self.seq += 1;
        header.flags = if self.next_first { FLAG_IS_FIRST } else { 0 }
            | if obs.observe_only {
                FLAG_CONTEXT_ONLY
            } else {
                0
            };
        let t_step = self.daemon.clock().now_ns();
        let answer = self.step(&header, &obs.images, t_in);
        let t_done = self.daemon.clock().now_ns();
        let answer = answer.ok_or_else(|| bad("the daemon gave no answer".into()))?;
        let acted = answer.status == STATUS_OK;
        if !acted && answer.reason != Reason::Ok.code() {
            let name = Reason::from_code(answer.reason).map_or("unknown", Reason::name);
            let why = self.daemon.take_error().map(|e| format!(": {e}"));
            return Err(bad(format!(
                "not served ({name}){}",
                why.unwrap_or_default()
            )));
        }
        self.next_first = false;
        let w = &mut self.reply;
        w.buf.clear();
        w.map(if acted { 3 } else { 2 });
        if acted {
            w.str("actions")
                .ndarray_f32(&[horizon, action_dim], &self.chunk);
        }
        // policy: the daemon's step (validate, policy, guard, log queue); server: from the
        // frame's arrival (decode and images too) to the end of that step.
        w.str("policy_timing")
            .map(1)
            .str("infer_ms")
            .f64(t_done.saturating_sub(t_step) as f64 / 1e6);
        w.str("server_timing")
            .map(if self.prev_written.is_some() { 3 } else { 1 });
        w.str("infer_ms")
            .f64(t_done.saturating_sub(t_in) as f64 / 1e6);
        if let Some((wall, cpu)) = self.prev_written {
            w.str("prev_total_ms").f64(wall as f64 / 1e6);
            w.str("prev_cpu_ms").f64(cpu as f64 / 1e6);
        }
        Ok(&self.reply.buf)
    }

    /// Checks that every camera sent its image and converts those not already HWC at the
    /// policy's size into their slot of `self.payload` (the rest are served where they
    /// lie in the frame).
    fn convert_images(&mut self, images: &[Option<ImageIn<'_>>]) -> Result<()> {
        let spec = self.daemon.shape().spec;
        let (h, w) = (spec.height as usize, spec.width as usize);
        let frame_len = h * w * 3;
        for (i, img) in images.iter().enumerate() {
            let img = img.ok_or_else(|| {
                bad(format!(
                    "no image from camera {:?} (the policy's {:?})",
                    self.map.sources()[i],
                    self.daemon.shape().camera_names[i]
                ))
            })?;
            if !img.is_hwc(h, w) {
                let out = &mut self.payload[i * frame_len..(i + 1) * frame_len];
                img.write_hwc(h, w, out, &mut self.scratch);
            }
        }
        Ok(())
    }

    /// One step of the daemon: its one answer's header, the chunk in `self.chunk`. Each
    /// camera's image is the frame's own bytes where `images` holds it at the policy's
    /// size and layout, else the converted copy in `self.payload`.
    fn step(
        &mut self,
        header: &ObservationHeader,
        images: &[Option<ImageIn<'_>>],
        t_in: u64,
    ) -> Option<ActionHeader> {
        let Self {
            daemon,
            chunk,
            payload,
            ..
        } = self;
        let spec = daemon.shape().spec;
        let (h, w) = (spec.height as usize, spec.width as usize);
        let mut few: [&[u8]; 8] = [&[]; 8];
        let mut many: Vec<&[u8]>;
        let cams: &mut [&[u8]] = if images.len() <= few.len() {
            &mut few[..images.len()]
        } else {
            many = vec![&[]; images.len()];
            &mut many
        };
        cameras(images, payload, h, w, cams);
        let mut answer = None;
        let mut publish = |a: &ActionHeader, c: &[f32]| {
            answer = Some(*a);
            chunk.clear();
            chunk.extend_from_slice(c);
            Ok(())
        };
        daemon.handle_observation(header, Images::Cameras(cams), t_in, &mut publish);
        answer
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{Engine, Shape};
    use robot_io::clock::ManualClock;
    use robot_io::guard::ActionGuard;
    use robot_io::payload::ObservationSpec;
    use robot_io::robot::{ActionLayout, RobotModel};
    use std::collections::BTreeMap;

    const URDF: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/yam_bimanual.urdf"
    );

    fn session() -> Session<ManualClock> {
        let layout =
            ActionLayout::yam_bimanual(&RobotModel::from_urdf_file(URDF).unwrap()).unwrap();
        let guard = ActionGuard::new(layout, vec![0.1; 14]).unwrap();
        let cams = vec!["cam0".to_string(), "cam1".to_string()];
        let engine = Engine::null(Shape {
            spec: ObservationSpec {
                state_dim: 14,
                n_cams: 2,
                height: 4,
                width: 4,
            },
            horizon: 2,
            action_dim: 14,
            camera_names: cams.clone(),
        });
        let d = Daemon::new(engine, guard, ManualClock::new(1_000), None, None).unwrap();
        let map: BTreeMap<String, String> = [("cam_high", "cam1"), ("cam_left_wrist", "cam0")]
            .into_iter()
            .map(|(a, b)| (a.into(), b.into()))
            .collect();
        let map = CameraMap::new(&map, &["cam_low".into()], &cams).unwrap();
        Session::new(d, Arc::new(map), "pick".into())
    }

    fn image(w: &mut Writer, shape: &[usize], fill: u8) {
        let n: usize = shape.iter().product();
        w.ndarray_u8(shape, &vec![fill; n]);
    }

    /// An ALOHA-style observation; `extra` appends (key writer) entries.
    fn obs(state: &[f32], cams: &[(&str, &[usize])], extra: &[(&str, Value<'_>)]) -> Vec<u8> {
        let mut w = Writer::default();
        w.map(2 + extra.len() as u32);
        w.str("state").ndarray_f32(&[state.len()], state);
        w.str("images").map(cams.len() as u32);
        for (i, (name, shape)) in cams.iter().enumerate() {
            w.str(name);
            image(&mut w, shape, i as u8 + 1);
        }
        for (k, v) in extra {
            w.str(k);
            match v {
                Value::Bool(b) => w.bool(*b),
                Value::Str(s) => w.str(s),
                Value::Int(i) => w.uint(*i as u64),
                _ => w.nil(),
            };
        }
        w.buf
    }

    const CAMS: [(&str, &[usize]); 3] = [
        ("cam_high", &[3, 4, 4]),
        ("cam_left_wrist", &[4, 4, 3]),
        ("cam_low", &[3, 9, 9]),
    ];

    fn actions(reply: &[u8]) -> Option<Vec<f32>> {
        let v = msgpack::decode(reply).unwrap();
        let m = v.as_map().unwrap();
        assert!(m.iter().any(|(k, _)| *k == Value::Str("server_timing")));
        m.iter()
            .find(|(k, _)| *k == Value::Str("actions"))
            .map(|(_, a)| NdArray::from_value(a).unwrap().unwrap().to_f32().unwrap())
    }

    #[test]
    fn an_observation_is_served_and_images_land_in_checkpoint_order() {
        let mut s = session();
        let q = [0.5f32; 14];
        let reply = s.handle(&obs(&q, &CAMS, &[]), 1_000).unwrap().to_vec();
        // The null policy repeats the state; the guard passes it (in limits, first step).
        assert_eq!(actions(&reply).unwrap(), q.repeat(2));
        // cam_left_wrist (fill 2) feeds cam0, cam_high (fill 1) cam1; cam_low is ignored.
        // cam0 is HWC at the policy's size: served from the frame itself, no copy.
        let frame = obs(&q, &CAMS, &[]);
        let v = msgpack::decode(&frame).unwrap();
        let o = parse(&v, &s.map, 2).unwrap();
        let mut cams: [&[u8]; 2] = [&[]; 2];
        cameras(&o.images, &s.payload, 4, 4, &mut cams);
        assert!(cams[0].len() == 48 && cams[0].iter().all(|v| *v == 2));
        assert!(frame.as_ptr_range().contains(&cams[0].as_ptr()));
        assert!(cams[1].len() == 48 && cams[1].iter().all(|v| *v == 1));
        assert_eq!(cams[1].as_ptr(), s.payload[48..].as_ptr());
        s.written(5_000, 4_000);
        let reply = s.handle(&obs(&q, &CAMS, &[]), 2_000).unwrap().to_vec();
        let v = msgpack::decode(&reply).unwrap();
        let timing = v.as_map().unwrap()[2].1.clone();
        assert_eq!(
            timing.as_map().unwrap()[1],
            (Value::Str("prev_total_ms"), Value::F64(0.005))
        );
        assert_eq!(s.daemon().counters().steps, 2);
        assert_eq!(s.daemon().episode(), 0);
    }

    #[test]
    fn reset_and_observe_only_keys() {
        let mut s = session();
        let q = [0.5f32; 14];
        s.handle(&obs(&q, &CAMS, &[]), 1).unwrap();
        let r = s
            .handle(&obs(&q, &CAMS, &[("observe_only", Value::Bool(true))]), 2)
            .unwrap()
            .to_vec();
        assert_eq!(actions(&r), None, "observe_only: no action");
        assert_eq!(s.daemon().counters().context_steps, 1);
        s.handle(&obs(&q, &CAMS, &[("reset", Value::Bool(true))]), 3)
            .unwrap();
        assert_eq!(s.daemon().episode(), 1);
        // A new prompt needs a new episode.
        let e = s
            .handle(&obs(&q, &CAMS, &[("prompt", Value::Str("stack"))]), 4)
            .unwrap_err();
        assert!(e.to_string().contains("prompt changed"), "{e}");
        let with_reset = [
            ("prompt", Value::Str("stack")),
            ("reset", Value::Bool(true)),
        ];
        s.handle(&obs(&q, &CAMS, &with_reset), 5).unwrap();
        assert_eq!(s.daemon().instruction(), "stack");
    }

    #[test]
    fn bad_observations_are_named_and_leave_the_episode_alone() {
        let mut s = session();
        let q = [0.5f32; 14];
        let mut nan = q;
        nan[3] = f32::NAN;
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (obs(&q[..13], &CAMS, &[]), "state has 13 values"),
            (obs(&nan, &CAMS, &[]), "state[3] is NaN"),
            (
                obs(&q, &CAMS[..1], &[]),
                "no image from camera \"cam_left_wrist\"",
            ),
            (
                obs(&q, &[("cam_right_wrist", &[3, 4, 4])], &[]),
                "unknown camera",
            ),
            (obs(&q, &[("cam_high", &[3, 4])], &[]), "not an RGB image"),
            (
                obs(&q, &CAMS, &[("reset", Value::Int(1))]),
                "reset must be a bool",
            ),
            (
                obs(&q, &CAMS, &[("noise", Value::Nil)]),
                "unknown key \"noise\"",
            ),
            (vec![0xc1], "not a msgpack marker"),
            (vec![0x93, 1, 2, 3], "not an observation map"),
        ];
        for (frame, want) in cases {
            let e = s.handle(&frame, 1).unwrap_err().to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
        assert_eq!(s.daemon().counters().observations, 0);
        // Still at the episode's start: the next good observation is its first step.
        s.handle(&obs(&q, &CAMS, &[]), 2).unwrap();
        assert_eq!(s.daemon().counters().steps, 1);
    }
}
