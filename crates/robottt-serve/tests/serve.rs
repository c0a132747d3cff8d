//! `robottt-serve` as a subprocess, driven through robot-io's iceoryx2 wrappers: the null
//! policy's hold-position chunks, holds with reason codes for bad input, the guard, the
//! control service, a checkpoint served bit-exactly like the in-process engine (same
//! seed), per-episode seeds on reset, and SIGTERM finishing the log. Each test has its
//! own robot name.

#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command as Process, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use robot_io::client::RobotClient;
use robot_io::clock::{Clock, SystemMonotonic};
use robot_io::guard::ActionGuard;
use robot_io::log::read_episode;
use robot_io::payload::{
    Command, ControlRequest, FLAG_IS_FIRST, ObservationHeader, ObservationSpec, Reason,
    STATUS_HOLD, STATUS_OK,
};
use robot_io::robot::{ActionDim, ActionLayout, RobotModel};
use robottt::{Observation, Policy, PolicyConfig, TensorRef};

const EXE: &str = env!("CARGO_BIN_EXE_robottt-serve");
const URDF: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../assets/yam_bimanual.urdf"
);

fn unique(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("cargo-{tag}-{}-{nanos}", std::process::id())
}

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(unique(tag));
    std::fs::create_dir_all(&d).unwrap();
    d
}

struct Daemon {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
}

impl Daemon {
    fn start(robot: &str, args: &[&str]) -> Daemon {
        let mut child = Process::new(EXE)
            .args(["--robot", robot, "--stats-every-s", "0"])
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        let stderr = child.stderr.take().unwrap();
        let l = Arc::clone(&lines);
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                l.lock().unwrap().push(line);
            }
        });
        let d = Daemon { child, lines };
        d.wait_for("ready");
        d
    }

    fn text(&self) -> String {
        self.lines.lock().unwrap().join("\n")
    }

    fn wait_for(&self, what: &str) {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if self.text().contains(what) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("no {what:?} from robottt-serve:\n{}", self.text());
    }

    fn terminate(mut self) -> i32 {
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let status = self.child.wait().unwrap();
        std::thread::sleep(Duration::from_millis(50));
        status.code().unwrap_or(-1)
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// robot-io's client with the tests' patience (a loaded CI machine).
fn client(robot: &str, max_payload: usize) -> RobotClient {
    RobotClient::connect(robot, max_payload)
        .unwrap()
        .with_timeout(Duration::from_secs(20))
}

fn header(state: &[f32], spec: &ObservationSpec) -> ObservationHeader {
    let mut h = ObservationHeader::new(0, SystemMonotonic.now_ns(), state, spec).unwrap();
    h.episode_id = 1;
    h
}

fn layout() -> ActionLayout {
    ActionLayout::yam_bimanual(&RobotModel::from_urdf_file(URDF).unwrap()).unwrap()
}

#[test]
fn null_policy_holds_position_and_answers_bad_input_with_reasons() {
    // The default spin (200 µs) in the daemon, none in the client.
    null_policy_case(&[], 0);
}

#[test]
fn null_policy_without_spin() {
    null_policy_case(&["--spin-us", "0"], 0);
}

#[test]
fn null_policy_spinning_on_both_sides() {
    null_policy_case(&["--spin-us", "1000"], 1_000_000);
}

/// The null-policy test with `daemon_args` added and the client spinning `client_spin_ns`.
// One scenario read top to bottom (tests and benches are exempt from the length bound).
#[allow(clippy::too_many_lines)]
fn null_policy_case(daemon_args: &[&str], client_spin_ns: u64) {
    let robot = unique("null");
    let logs = tmpdir("null-logs");
    let spec = ObservationSpec {
        state_dim: 14,
        n_cams: 2,
        height: 8,
        width: 8,
    };
    let d = Daemon::start(
        &robot,
        &[
            "--policy",
            "null",
            "--null-cameras",
            "2",
            "--null-image-size",
            "8",
            "--null-horizon",
            "4",
            "--log-dir",
            logs.to_str().unwrap(),
        ]
        .into_iter()
        .chain(daemon_args.iter().copied())
        .collect::<Vec<_>>(),
    );
    let mut c = client(&robot, spec.payload_len() + 64).with_spin_ns(client_spin_ns);
    let images = vec![7u8; spec.payload_len()];
    let lay = layout();
    // A state inside the limits: the hold-position chunk is the state, four times.
    let state: Vec<f32> = (0..14)
        .map(|i| ((lay.lower[i] + lay.upper[i]) / 2.0) as f32)
        .collect();
    let mut h = header(&state, &spec);
    h.flags = FLAG_IS_FIRST;
    let a = c.send(h, &images).unwrap();
    assert_eq!((a.status(), a.reason()), (STATUS_OK, 0));
    assert_eq!(a.chunk, state.repeat(4));

    let bad = |c: &mut RobotClient, f: &dyn Fn(&mut ObservationHeader), payload: &[u8]| {
        let mut h = header(&state, &spec);
        f(&mut h);
        let a = c.send(h, payload).unwrap();
        assert_eq!(a.status(), STATUS_HOLD);
        // The hold target: the last applied command over the whole chunk.
        assert_eq!(a.chunk, state.repeat(4));
        Reason::from_code(a.reason()).unwrap()
    };
    assert_eq!(
        bad(&mut c, &|h| h.state[3] = f32::NAN, &images),
        Reason::NonFiniteState
    );
    assert_eq!(
        bad(&mut c, &|h| h.flags = 1 << 7, &images),
        Reason::UnknownFlags
    );
    assert_eq!(
        bad(&mut c, &|h| h.state_dim = 13, &images),
        Reason::StateDimMismatch
    );
    assert_eq!(
        bad(&mut c, &|h| h.state_dim = 1000, &images),
        Reason::StateDimOverCapacity
    );
    assert_eq!(
        bad(&mut c, &|h| h.height = 9, &images),
        Reason::ImageShapeMismatch
    );
    assert_eq!(
        bad(&mut c, &|h| h.width = u32::MAX, &images),
        Reason::ImageShapeOutOfBounds
    );
    assert_eq!(
        bad(&mut c, &|_| {}, &images[1..]),
        Reason::PayloadLengthMismatch
    );
    assert_eq!(bad(&mut c, &|h| h.stamp_ns = 0, &images), Reason::Stale);

    // Far out of limits: the guard holds each step within the velocity limit (0.1 rad,
    // 0.1 gripper units per step by default) from the last applied command.
    let far = vec![100.0f32; 14];
    let a = c.send(header(&far, &spec), &images).unwrap();
    assert_eq!(a.status(), STATUS_OK);
    let guard = ActionGuard::new(lay.clone(), vec![0.1; 14]).unwrap();
    let mut want = far.repeat(4);
    guard.apply_chunk(&mut want, Some(&state)).unwrap();
    assert_eq!(a.chunk, want);
    for (i, v) in a.chunk[..14].iter().enumerate() {
        assert!((f64::from(*v) - f64::from(state[i])).abs() <= 0.1 + 1e-6);
    }

    let stats = c.control(Command::Stats, "").unwrap();
    assert_eq!(stats.status, 0);
    assert_eq!((stats.steps, stats.holds), (10, 8));
    let json: serde_json::Value = serde_json::from_str(stats.message().unwrap()).unwrap();
    assert_eq!(json["kind"], "null");
    assert_eq!(json["ok"], 2);
    assert_eq!(json["clamped"], 1);
    let snap = c.control(Command::Snapshot, "/nonexistent/x.bin").unwrap();
    assert_eq!(snap.status, 1);
    assert!(snap.message().unwrap().contains("null policy"));

    assert_eq!(d.terminate(), 0);
    let files: Vec<PathBuf> = std::fs::read_dir(&logs)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let ep = read_episode(&files[0]).unwrap();
    assert_eq!(ep.len, 2, "only the served steps are logged");
    assert!(!ep.truncated());
    assert_eq!(ep.action[..14], state[..]);
    let _ = std::fs::remove_dir_all(&logs);
}

#[test]
fn a_checkpoint_is_served_like_the_in_process_engine() {
    let dir = tmpdir("ckpt");
    let ckpt = dir.join("tiny.safetensors");
    let cfg = PolicyConfig {
        d_model: 64,
        n_heads: 2,
        horizon: 8,
        image_size: 16,
        n_cams: 2,
        ..PolicyConfig::preset("tiny", robottt::MixerKind::TttMlp).unwrap()
    };
    robottt::checkpoint::random_checkpoint(&ckpt, &cfg, 11).unwrap();
    let robot = unique("ckpt");
    let d = Daemon::start(
        &robot,
        &[
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--seed",
            "3",
            "--instruction",
            "wave",
            "--max-velocity",
            "0.2",
        ],
    );
    let mut policy = Policy::load(&ckpt).unwrap();
    policy.set_seed(3);
    let guard = ActionGuard::new(
        layout(),
        layout()
            .dims
            .iter()
            .map(|d| match d {
                ActionDim::Joint(_) => 0.2,
                ActionDim::Gripper(_) => 0.1,
            })
            .collect(),
    )
    .unwrap();
    let spec = ObservationSpec {
        state_dim: 14,
        n_cams: 2,
        height: 16,
        width: 16,
    };
    let mut c = client(&robot, spec.payload_len());
    let mut previous: Option<Vec<f32>> = None;
    for t in 0..40u64 {
        let state: Vec<f32> = (0..14).map(|i| ((t + i) % 5) as f32 * 0.1).collect();
        let images: Vec<u8> = (0..spec.payload_len())
            .map(|i| ((i as u64 * 31 + t * 7) % 251) as u8)
            .collect();
        let mut h = header(&state, &spec);
        if t == 0 {
            h.flags = FLAG_IS_FIRST;
        }
        let a = c.send(h, &images).unwrap();
        assert_eq!(a.status(), STATUS_OK, "step {t}: reason {}", a.reason());
        let raw = policy
            .step(&Observation {
                images: TensorRef::new(&images, &[2, 16, 16, 3]),
                state: TensorRef::vector(&state),
                instruction: "wave",
                is_first: t == 0,
                noise: None,
            })
            .unwrap();
        let mut want = raw.values.clone();
        guard
            .apply_chunk(&mut want, Some(previous.as_deref().unwrap_or(&state)))
            .unwrap();
        assert_eq!(a.chunk, want, "step {t}");
        previous = Some(want[..14].to_vec());
    }
    let stats = c.control(Command::Stats, "").unwrap();
    assert_eq!(stats.context_len, 40);
    let reset = c.control(Command::Reset, "").unwrap();
    assert_eq!((reset.status, reset.context_len), (0, 0));
    assert_eq!(d.terminate(), 0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tiny random checkpoint in a fresh folder (removed by the caller).
fn tiny_checkpoint(tag: &str) -> (PathBuf, PathBuf, ObservationSpec) {
    let dir = tmpdir(tag);
    let ckpt = dir.join("tiny.safetensors");
    let cfg = PolicyConfig {
        d_model: 64,
        n_heads: 2,
        horizon: 8,
        image_size: 16,
        n_cams: 2,
        ..PolicyConfig::preset("tiny", robottt::MixerKind::TttMlp).unwrap()
    };
    robottt::checkpoint::random_checkpoint(&ckpt, &cfg, 11).unwrap();
    let spec = ObservationSpec {
        state_dim: 14,
        n_cams: 2,
        height: 16,
        width: 16,
    };
    (dir, ckpt, spec)
}

#[test]
fn a_reset_seed_is_the_episodes_noise_seed() {
    let (dir, ckpt, spec) = tiny_checkpoint("seeds");
    let robot = unique("seeds");
    // A loose guard, so that clamping cannot hide a difference in the noise.
    let d = Daemon::start(
        &robot,
        &[
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--seed",
            "3",
            "--max-velocity",
            "100",
            "--max-gripper-step",
            "100",
        ],
    );
    let mut c = client(&robot, spec.payload_len());
    // The same observations in every episode, the first one marked is_first (which
    // reseeds too: with the episode's seed, not with --seed).
    let episode = |c: &mut RobotClient| -> Vec<Vec<f32>> {
        (0..6u64)
            .map(|t| {
                let state: Vec<f32> = (0..14).map(|i| ((t + i) % 5) as f32 * 0.1).collect();
                let images: Vec<u8> = (0..spec.payload_len())
                    .map(|i| ((i as u64 * 31 + t * 7) % 251) as u8)
                    .collect();
                let mut h = header(&state, &spec);
                if t == 0 {
                    h.flags = FLAG_IS_FIRST;
                }
                let a = c.send(h, &images).unwrap();
                assert_eq!(a.status(), STATUS_OK, "step {t}: reason {}", a.reason());
                a.chunk
            })
            .collect()
    };
    let reset = |c: &mut RobotClient, seed: Option<u64>| {
        let r = c.request(&ControlRequest::reset(seed)).unwrap();
        assert_eq!((r.status, r.context_len), (0, 0), "{:?}", r.message());
    };
    let from_start = episode(&mut c); // no reset yet: --seed
    reset(&mut c, Some(5));
    let five = episode(&mut c);
    reset(&mut c, Some(5));
    assert_eq!(episode(&mut c), five, "the same seed, the same chunks");
    reset(&mut c, Some(6));
    let six = episode(&mut c);
    assert_ne!(
        six[0], five[0],
        "another seed, other noise from the first step"
    );
    reset(&mut c, None);
    let unseeded = episode(&mut c);
    assert_eq!(
        unseeded, from_start,
        "a reset without a seed draws from --seed"
    );
    assert_ne!(unseeded[0], five[0]);
    reset(&mut c, Some(3));
    assert_eq!(episode(&mut c), from_start, "seed 3 is --seed 3");
    reset(&mut c, Some(u64::MAX));
    assert_eq!(episode(&mut c).len(), 6);

    // Bad requests are refused with a message; the daemon keeps serving.
    let mut bad = ControlRequest::reset(Some(5));
    bad.flags |= 1 << 5;
    let r = c.request(&bad).unwrap();
    assert_eq!(r.status, 1);
    assert!(r.message().unwrap().contains("flag"), "{:?}", r.message());
    let mut bad = ControlRequest::new(Command::Stats, "").unwrap();
    bad.flags = robot_io::payload::CONTROL_FLAG_SEED;
    let r = c.request(&bad).unwrap();
    assert_eq!(r.status, 1);
    assert!(
        r.message().unwrap().contains("reset only"),
        "{:?}",
        r.message()
    );
    assert_eq!(c.control(Command::Stats, "").unwrap().status, 0);
    assert_eq!(d.terminate(), 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_configuration_is_a_clear_error() {
    let out = Process::new(EXE).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--checkpoint"), "{err}");
    let out = Process::new(EXE)
        .args(["--checkpoint", "/nonexistent/model.safetensors"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/model.safetensors"));
    let cfg = tmpdir("cfg").join("serve.toml");
    std::fs::write(&cfg, "policy = \"null\"\nmax_velocty = 1\n").unwrap();
    let out = Process::new(EXE)
        .args(["--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("max_velocty"));
    let help = Process::new(EXE).arg("--help").output().unwrap();
    assert!(help.status.success());
    let help = String::from_utf8_lossy(&help.stdout);
    for opt in [
        "--checkpoint",
        "--robot",
        "--log-dir",
        "--urdf",
        "--max-velocity",
        "--stale-ms",
        "--stats-every-s",
        "--policy",
        "--spin-us",
    ] {
        assert!(help.contains(opt), "--help lacks {opt}");
    }
}
