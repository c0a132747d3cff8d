//! The daemon's options: a clap command line and an optional TOML file with the same
//! keys (`--max-velocity` on the command line is `max_velocity` in the file). A value on
//! the command line wins over the file; a value in neither takes its default.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use clap::Parser;
use serde::Deserialize;

use crate::error::{Error, Result};
use crate::openpi::{
    DEFAULT_MAX_CONNECTIONS, DEFAULT_MAX_MESSAGE_MIB, MAX_CONNECTIONS, MAX_MESSAGE_MIB,
    OpenpiConfig,
};

/// Default robot name (service names `robottt/<robot>/...`).
pub const DEFAULT_ROBOT: &str = "yam-bimanual";
/// Default largest joint move per control step, rad.
pub const DEFAULT_MAX_VELOCITY: f64 = 0.1;
/// Default largest gripper move per control step, gripper units ([0, 1]).
pub const DEFAULT_MAX_GRIPPER_STEP: f64 = 0.1;
/// Default largest observation age, ms.
pub const DEFAULT_STALE_MS: u64 = 200;
/// Default stats period, s.
pub const DEFAULT_STATS_EVERY_S: f64 = 10.0;
/// Default log queue capacity, steps.
pub const DEFAULT_LOG_QUEUE: usize = 64;
/// Steps per log file (10 minutes at 30 Hz): each file's MCAP index is held in memory
/// until the file is finished, about 450 bytes per flushed chunk (docs/serve.md "Logging").
pub const DEFAULT_LOG_PART_STEPS: u64 = 18_000;
/// Default control rate written to the log metadata, Hz.
pub const DEFAULT_FPS: f64 = 30.0;
/// Default spin before each sleep, µs (docs/serve.md "Spin, then sleep"): long enough to
/// catch a client that answers a chunk with its next observation at once (tens of µs),
/// short enough to cost at most 0.6% of a core at 30 Hz when the next one is 33 ms off.
pub const DEFAULT_SPIN_US: u64 = 200;
/// The largest spin accepted, µs (a tenth of a second of a burnt core per answer).
pub const MAX_SPIN_US: u64 = 100_000;
/// Largest log queue, steps (about 2 min at 30 Hz): each queued step holds its images.
pub const MAX_LOG_QUEUE: usize = 4096;
/// The URDF shipped with the repository.
pub const SHIPPED_URDF: &str = "assets/yam_bimanual.urdf";

/// robottt-serve: serves a RoboTTT policy over iceoryx2 shared memory (docs/design.md §6).
///
/// Subscribes to robottt/<robot>/observation, publishes one action chunk per observation
/// on robottt/<robot>/action, answers robottt/<robot>/control (reset, load context,
/// snapshot, restore, stats), and logs every step to MCAP. See docs/serve.md.
#[derive(Debug, Clone, Default, Parser)]
#[command(name = "robottt-serve", version, about, long_about)]
pub struct Cli {
    /// TOML file with any of the options below (keys with underscores, e.g.
    /// `max_velocity = 0.05`); command-line values win.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The policy checkpoint (model.safetensors); required unless --policy null.
    #[arg(long, value_name = "PATH")]
    pub checkpoint: Option<PathBuf>,
    /// `checkpoint` (default) or `null`: answer every observation with a hold-position
    /// chunk (the observed state, or zeros) without a model, e.g. for the transport bench.
    #[arg(long, value_name = "KIND")]
    pub policy: Option<String>,
    /// Robot name in the service names [default: yam-bimanual].
    #[arg(long, value_name = "NAME")]
    pub robot: Option<String>,
    /// Folder for the episode logs (one MCAP file per episode); no logging without it.
    #[arg(long, value_name = "DIR")]
    pub log_dir: Option<PathBuf>,
    /// URDF with the joint limits [default: assets/yam_bimanual.urdf].
    #[arg(long, value_name = "PATH")]
    pub urdf: Option<PathBuf>,
    /// Largest joint move per control step, rad [default: 0.1].
    #[arg(long, value_name = "RAD_PER_STEP")]
    pub max_velocity: Option<f64>,
    /// Largest gripper move per control step, gripper units [default: 0.1].
    #[arg(long, value_name = "UNITS_PER_STEP")]
    pub max_gripper_step: Option<f64>,
    /// Hold on observations older than this (stamp vs CLOCK_MONOTONIC), ms; 0 = never
    /// [default: 200].
    #[arg(long, value_name = "N")]
    pub stale_ms: Option<u64>,
    /// End the episode (its log finished, outcome unknown) when no observation came for
    /// N seconds: a client that died mid-episode; 0 = never [default: 0].
    #[arg(long, value_name = "N")]
    pub idle_end_s: Option<f64>,
    /// Print a stats line to stderr every N seconds; 0 = never [default: 10].
    #[arg(long, value_name = "N")]
    pub stats_every_s: Option<f64>,
    /// Seed of the policy's noise generator, reseeded at every reset that carries no seed
    /// of its own [default: 0].
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Language instruction for every step [default: the checkpoint's, else empty].
    #[arg(long, value_name = "TEXT")]
    pub instruction: Option<String>,
    /// Task name written to the log metadata [default: serve].
    #[arg(long, value_name = "NAME")]
    pub task: Option<String>,
    /// Control rate written to the log metadata, Hz [default: 30].
    #[arg(long, value_name = "HZ")]
    pub fps: Option<f64>,
    /// Steps the log queue holds before records are dropped, 1 to 4096 [default: 64].
    #[arg(long, value_name = "N")]
    pub log_queue: Option<usize>,
    /// Steps per log file: a longer episode goes on in linked `-partN` files, so the
    /// writer's index stays bounded; 0 = one file per episode [default: 18000, 10 min at
    /// 30 Hz].
    #[arg(long, value_name = "N")]
    pub log_part_steps: Option<u64>,
    /// Poll for the next observation or control request for up to N µs before sleeping
    /// on the event (no vCPU wake-up for one that comes within it); keeps this core busy
    /// (yielding) for up to N µs after each answer; 0 = sleep at once [default: 200].
    #[arg(long, value_name = "N")]
    pub spin_us: Option<u64>,
    /// Crash-resume: keep everything the next action depends on in DIR/resume.bin
    /// (written atomically), and continue the episode from it at start (docs/serve.md
    /// "Crash-resume"); off without it.
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// Write the resume file every N observations (and at every reset and at shutdown); a
    /// restart then repeats up to N − 1 steps' worth of state [default: 1].
    #[arg(long, value_name = "N")]
    pub state_every: Option<u64>,
    /// After every step pull the TTT fast weights part of the way back to W0,
    /// W ← W0 + (1 − λ)(W − W0): bounds their drift over very long episodes; 0 is the
    /// trained recipe (docs/model.md "State decay") [default: 0].
    #[arg(long, value_name = "LAMBDA")]
    pub state_decay: Option<f32>,
    /// Threads a step's large products may use (`Policy::set_threads`; on a 2-vCPU AMD
    /// machine two were slower than one, docs/benchmarks.md) [default: 1].
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Null policy: cameras per observation [default: 3].
    #[arg(long, value_name = "N")]
    pub null_cameras: Option<u32>,
    /// Null policy: image side, pixels [default: 224].
    #[arg(long, value_name = "PX")]
    pub null_image_size: Option<u32>,
    /// Null policy: state dimension [default: 14].
    #[arg(long, value_name = "N")]
    pub null_state_dim: Option<u32>,
    /// Null policy: chunk length H [default: 16].
    #[arg(long, value_name = "N")]
    pub null_horizon: Option<u32>,
    /// Also serve openpi clients (openpi-client's WebsocketClientPolicy) on HOST:PORT, an
    /// IP address (a bare PORT: 127.0.0.1; :0 picks a free port); off by default. The
    /// camera map (`openpi_cameras`) and `openpi_reset_pose` are config-file keys. See
    /// docs/robots.md "openpi clients".
    #[arg(long, value_name = "HOST:PORT")]
    pub openpi_listen: Option<String>,
    /// Concurrent openpi connections, each its own episode; one more is refused (HTTP
    /// 503) [default: 1].
    #[arg(long, value_name = "N")]
    pub openpi_max_connections: Option<usize>,
    /// Largest openpi websocket message, MiB [default: 64].
    #[arg(long, value_name = "MIB")]
    pub openpi_max_message_mib: Option<usize>,
}

/// The TOML file: the same options as [`Cli`] (except `config`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    checkpoint: Option<PathBuf>,
    policy: Option<String>,
    robot: Option<String>,
    log_dir: Option<PathBuf>,
    urdf: Option<PathBuf>,
    max_velocity: Option<f64>,
    max_gripper_step: Option<f64>,
    stale_ms: Option<u64>,
    stats_every_s: Option<f64>,
    idle_end_s: Option<f64>,
    seed: Option<u64>,
    instruction: Option<String>,
    task: Option<String>,
    fps: Option<f64>,
    log_queue: Option<usize>,
    log_part_steps: Option<u64>,
    spin_us: Option<u64>,
    state_dir: Option<PathBuf>,
    state_every: Option<u64>,
    state_decay: Option<f32>,
    threads: Option<usize>,
    null_cameras: Option<u32>,
    null_image_size: Option<u32>,
    null_state_dim: Option<u32>,
    null_horizon: Option<u32>,
    openpi_listen: Option<String>,
    openpi_max_connections: Option<usize>,
    openpi_max_message_mib: Option<usize>,
    /// openpi camera name → the checkpoint's camera name (file only).
    openpi_cameras: Option<BTreeMap<String, String>>,
    /// openpi camera names sent by the client and not used (file only).
    openpi_ignore_cameras: Option<Vec<String>>,
    /// `reset_pose` of the metadata, the action layout's values (file only).
    openpi_reset_pose: Option<Vec<f64>>,
}

/// What serves the observations.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyChoice {
    /// A checkpoint loaded with `robottt::Policy::load`.
    Checkpoint(PathBuf),
    /// The null policy: hold-position chunks of this shape.
    Null {
        /// Cameras.
        n_cams: u32,
        /// Image side, pixels.
        image_size: u32,
        /// State dimension.
        state_dim: u32,
        /// Chunk length.
        horizon: u32,
    },
}

/// The validated configuration of one daemon run.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeConfig {
    /// What serves.
    pub policy: PolicyChoice,
    /// Robot name of the services.
    pub robot: String,
    /// Log folder; `None` turns logging off.
    pub log_dir: Option<PathBuf>,
    /// URDF with the joint limits.
    pub urdf: PathBuf,
    /// Largest joint move per step, rad.
    pub max_velocity: f64,
    /// Largest gripper move per step.
    pub max_gripper_step: f64,
    /// Largest observation age, ns; `None` = never stale.
    pub stale_ns: Option<u64>,
    /// Stats period, s; `None` = no stats line.
    pub stats_every_s: Option<f64>,
    /// Silence after which an episode is ended, ns; `None` = never.
    pub idle_end_ns: Option<u64>,
    /// Noise seed.
    pub seed: u64,
    /// Instruction override.
    pub instruction: Option<String>,
    /// Task name for the log.
    pub task: String,
    /// Control rate for the log, Hz.
    pub fps: f64,
    /// Log queue capacity.
    pub log_queue: usize,
    /// Steps per log file before the next part; `None` = one file per episode.
    pub log_part_steps: Option<u64>,
    /// Spin before each sleep, ns; 0 = none.
    pub spin_ns: u64,
    /// Crash-resume folder; `None` = off.
    pub state_dir: Option<PathBuf>,
    /// Observations between two writes of the resume file (≥ 1).
    pub state_every: u64,
    /// λ of the state decay (`Policy::set_state_decay`); 0 = off.
    pub state_decay: f32,
    /// Threads of a step's products (`Policy::set_threads`), 1 to 1024.
    pub threads: usize,
    /// The openpi endpoint; `None` = off.
    pub openpi: Option<OpenpiConfig>,
}

fn positive(what: &str, v: f64) -> Result<f64> {
    // An infinite bound would switch the guard off without saying so.
    if !v.is_finite() || v <= 0.0 {
        return Err(Error::Config(format!(
            "{what} must be a finite positive number, got {v}"
        )));
    }
    Ok(v)
}

fn nonzero(what: &str, v: u32) -> Result<u32> {
    if v == 0 {
        return Err(Error::Config(format!("{what} must be at least 1")));
    }
    Ok(v)
}

/// Reads and parses a TOML config file.
pub fn read_file(path: &Path) -> Result<FileConfig> {
    let text =
        std::fs::read_to_string(path).map_err(|e| Error::file("read config file", path, e))?;
    toml::from_str(&text).map_err(|e| Error::Config(format!("config file {}: {e}", path.display())))
}

/// The shipped URDF: `assets/yam_bimanual.urdf` under the working directory, else the
/// one in this source tree.
fn default_urdf() -> PathBuf {
    let local = PathBuf::from(SHIPPED_URDF);
    if local.is_file() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(SHIPPED_URDF)
}

impl ServeConfig {
    /// Merges the command line over the file (read if `cli.config` is set) and checks
    /// every value.
    pub fn from_cli(cli: &Cli) -> Result<Self> {
        let file = match &cli.config {
            Some(p) => read_file(p)?,
            None => FileConfig::default(),
        };
        Self::merge(cli, &file)
    }

    /// Merges `cli` over `file` (no file access) and checks every value.
    pub fn merge(cli: &Cli, file: &FileConfig) -> Result<Self> {
        macro_rules! pick {
            ($f:ident) => {
                cli.$f.clone().or_else(|| file.$f.clone())
            };
        }
        let policy = policy_choice(cli, file)?;
        let robot = pick!(robot).unwrap_or_else(|| DEFAULT_ROBOT.into());
        let robot_ok = !robot.is_empty()
            && robot
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if !robot_ok {
            return Err(Error::Config(format!(
                "robot name {robot:?} must be non-empty ASCII letters, digits, '-' or '_'"
            )));
        }
        let max_velocity = positive(
            "max_velocity",
            pick!(max_velocity).unwrap_or(DEFAULT_MAX_VELOCITY),
        )?;
        let max_gripper_step = positive(
            "max_gripper_step",
            pick!(max_gripper_step).unwrap_or(DEFAULT_MAX_GRIPPER_STEP),
        )?;
        let stale_ms = pick!(stale_ms).unwrap_or(DEFAULT_STALE_MS);
        let idle = pick!(idle_end_s).unwrap_or(0.0);
        if !idle.is_finite() || !(0.0..=86_400.0).contains(&idle) {
            return Err(Error::Config(format!(
                "idle_end_s must be between 0 and 86400 (s), got {idle}"
            )));
        }
        let stats = pick!(stats_every_s).unwrap_or(DEFAULT_STATS_EVERY_S);
        if !stats.is_finite() || stats < 0.0 {
            return Err(Error::Config(format!(
                "stats_every_s must be a finite number >= 0, got {stats}"
            )));
        }
        let fps = positive("fps", pick!(fps).unwrap_or(DEFAULT_FPS))?;
        let log_queue = pick!(log_queue).unwrap_or(DEFAULT_LOG_QUEUE);
        if !(1..=MAX_LOG_QUEUE).contains(&log_queue) {
            return Err(Error::Config(format!(
                "log_queue must be between 1 and {MAX_LOG_QUEUE} steps, got {log_queue}"
            )));
        }
        let log_part_steps = pick!(log_part_steps).unwrap_or(DEFAULT_LOG_PART_STEPS);
        let state_every = pick!(state_every).unwrap_or(1);
        if state_every == 0 {
            return Err(Error::Config("state_every must be at least 1".into()));
        }
        let state_decay = pick!(state_decay).unwrap_or(0.0);
        if !(0.0..1.0).contains(&state_decay) {
            return Err(Error::Config(format!(
                "state_decay must be in [0, 1), got {state_decay}"
            )));
        }
        let threads = pick!(threads).unwrap_or(1);
        if !(1..=1024).contains(&threads) {
            return Err(Error::Config(format!(
                "threads must be 1 to 1024, got {threads}"
            )));
        }
        let spin_us = pick!(spin_us).unwrap_or(DEFAULT_SPIN_US);
        if spin_us > MAX_SPIN_US {
            return Err(Error::Config(format!(
                "spin_us must be at most {MAX_SPIN_US} (µs), got {spin_us}"
            )));
        }
        Ok(Self {
            policy,
            robot,
            log_dir: pick!(log_dir),
            urdf: pick!(urdf).unwrap_or_else(default_urdf),
            max_velocity,
            max_gripper_step,
            stale_ns: (stale_ms > 0).then(|| stale_ms.saturating_mul(1_000_000)),
            stats_every_s: (stats > 0.0).then_some(stats),
            idle_end_ns: (idle > 0.0).then_some((idle * 1e9) as u64),
            seed: pick!(seed).unwrap_or(0),
            instruction: pick!(instruction),
            task: pick!(task).unwrap_or_else(|| "serve".into()),
            fps,
            log_queue,
            log_part_steps: (log_part_steps > 0).then_some(log_part_steps),
            spin_ns: spin_us * 1_000,
            state_dir: pick!(state_dir),
            state_every,
            state_decay,
            threads,
            openpi: openpi(cli, file)?,
        })
    }
}

/// `--policy` and what it needs: a checkpoint, or the null policy's shapes.
fn policy_choice(cli: &Cli, file: &FileConfig) -> Result<PolicyChoice> {
    macro_rules! pick {
        ($f:ident) => {
            cli.$f.clone().or_else(|| file.$f.clone())
        };
    }
    let kind = pick!(policy).unwrap_or_else(|| "checkpoint".into());
    let checkpoint = pick!(checkpoint);
    match kind.as_str() {
        "checkpoint" => Ok(PolicyChoice::Checkpoint(
            checkpoint.ok_or(Error::Config(
                "no policy: give --checkpoint model.safetensors (or --policy null for the \
                 hold-position policy)"
                    .into(),
            ))?,
        )),
        "null" => {
            if checkpoint.is_some() {
                return Err(Error::Config("--policy null takes no --checkpoint".into()));
            }
            Ok(PolicyChoice::Null {
                n_cams: nonzero("null_cameras", pick!(null_cameras).unwrap_or(3))?,
                image_size: nonzero("null_image_size", pick!(null_image_size).unwrap_or(224))?,
                state_dim: pick!(null_state_dim).unwrap_or(14),
                horizon: nonzero("null_horizon", pick!(null_horizon).unwrap_or(16))?,
            })
        }
        other => Err(Error::Config(format!(
            "--policy must be `checkpoint` or `null`, got {other:?}"
        ))),
    }
}

/// The openpi endpoint's options: all of them need `openpi_listen`.
fn openpi(cli: &Cli, file: &FileConfig) -> Result<Option<OpenpiConfig>> {
    let listen = cli
        .openpi_listen
        .clone()
        .or_else(|| file.openpi_listen.clone());
    let max_connections = cli.openpi_max_connections.or(file.openpi_max_connections);
    let max_mib = cli.openpi_max_message_mib.or(file.openpi_max_message_mib);
    let Some(listen) = listen else {
        let given = [
            ("openpi_max_connections", max_connections.is_some()),
            ("openpi_max_message_mib", max_mib.is_some()),
            ("openpi_cameras", file.openpi_cameras.is_some()),
            (
                "openpi_ignore_cameras",
                file.openpi_ignore_cameras.is_some(),
            ),
            ("openpi_reset_pose", file.openpi_reset_pose.is_some()),
        ];
        if let Some((name, _)) = given.iter().find(|(_, g)| *g) {
            return Err(Error::Config(format!(
                "{name} is given but the openpi endpoint is off (no openpi_listen)"
            )));
        }
        return Ok(None);
    };
    let max_connections = max_connections.unwrap_or(DEFAULT_MAX_CONNECTIONS);
    if !(1..=MAX_CONNECTIONS).contains(&max_connections) {
        return Err(Error::Config(format!(
            "openpi_max_connections must be 1..={MAX_CONNECTIONS}, got {max_connections}"
        )));
    }
    let max_mib = max_mib.unwrap_or(DEFAULT_MAX_MESSAGE_MIB);
    if !(1..=MAX_MESSAGE_MIB).contains(&max_mib) {
        return Err(Error::Config(format!(
            "openpi_max_message_mib must be 1..={MAX_MESSAGE_MIB}, got {max_mib}"
        )));
    }
    if let Some(p) = &file.openpi_reset_pose
        && p.iter().any(|v| !v.is_finite())
    {
        return Err(Error::Config(format!(
            "openpi_reset_pose must be finite numbers, got {p:?}"
        )));
    }
    Ok(Some(OpenpiConfig {
        listen: OpenpiConfig::parse_listen(&listen)?,
        max_connections,
        max_message_bytes: max_mib << 20,
        cameras: file.openpi_cameras.clone().unwrap_or_default(),
        ignore_cameras: file.openpi_ignore_cameras.clone().unwrap_or_default(),
        reset_pose: file.openpi_reset_pose.clone(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cli(args: &[&str]) -> Cli {
        let mut v = vec!["robottt-serve"];
        v.extend_from_slice(args);
        Cli::try_parse_from(v).unwrap()
    }

    #[test]
    fn command_line_wins_over_the_file() {
        let file: FileConfig = toml::from_str(
            "checkpoint = \"a.safetensors\"\nmax_velocity = 0.5\nstale_ms = 0\nrobot = \"r1\"\n",
        )
        .unwrap();
        let c = ServeConfig::merge(&cli(&["--max-velocity", "0.2"]), &file).unwrap();
        assert_eq!(c.policy, PolicyChoice::Checkpoint("a.safetensors".into()));
        assert_eq!(c.max_velocity, 0.2);
        assert_eq!(c.stale_ns, None);
        assert_eq!(c.robot, "r1");
        assert_eq!(c.max_gripper_step, DEFAULT_MAX_GRIPPER_STEP);
        assert_eq!(c.stats_every_s, Some(DEFAULT_STATS_EVERY_S));
        assert_eq!(c.spin_ns, DEFAULT_SPIN_US * 1_000);
        let c = ServeConfig::merge(&cli(&["--robot", "r2", "--stale-ms", "5"]), &file).unwrap();
        assert_eq!(c.robot, "r2");
        assert_eq!(c.stale_ns, Some(5_000_000));
        let spin: FileConfig = toml::from_str("policy = \"null\"\nspin_us = 50\n").unwrap();
        assert_eq!(
            ServeConfig::merge(&cli(&[]), &spin).unwrap().spin_ns,
            50_000
        );
        let c = ServeConfig::merge(&cli(&["--spin-us", "0"]), &spin).unwrap();
        assert_eq!(c.spin_ns, 0);
        assert_eq!(c.log_part_steps, Some(DEFAULT_LOG_PART_STEPS));
        let parts: FileConfig = toml::from_str("policy = \"null\"\nlog_part_steps = 0\n").unwrap();
        assert_eq!(
            ServeConfig::merge(&cli(&[]), &parts)
                .unwrap()
                .log_part_steps,
            None
        );
        let c = ServeConfig::merge(&cli(&["--log-part-steps", "500"]), &parts).unwrap();
        assert_eq!(c.log_part_steps, Some(500));
    }

    #[test]
    fn bad_values_are_named() {
        let none = FileConfig::default();
        let err = |args: &[&str]| {
            ServeConfig::merge(&cli(args), &none)
                .unwrap_err()
                .to_string()
        };
        assert!(err(&[]).contains("--checkpoint"));
        assert!(err(&["--policy", "nul"]).contains("`null`"));
        assert!(err(&["--policy", "null", "--max-velocity=-1"]).contains("max_velocity"));
        assert!(err(&["--policy", "null", "--max-velocity=inf"]).contains("max_velocity"));
        assert!(err(&["--policy", "null", "--max-gripper-step=inf"]).contains("max_gripper_step"));
        assert!(err(&["--policy", "null", "--fps=inf"]).contains("fps"));
        assert!(err(&["--policy", "null", "--log-queue=0"]).contains("log_queue"));
        assert!(err(&["--policy", "null", "--state-every=0"]).contains("state_every"));
        assert!(err(&["--policy", "null", "--state-decay=1"]).contains("state_decay"));
        assert!(err(&["--policy", "null", "--state-decay=nan"]).contains("state_decay"));
        assert!(err(&["--policy", "null", "--state-decay=-0.1"]).contains("state_decay"));
        assert!(err(&["--policy", "null", "--threads=0"]).contains("threads"));
        assert!(err(&["--policy", "null", "--idle-end-s=-1"]).contains("idle_end_s"));
        assert!(err(&["--policy", "null", "--idle-end-s=nan"]).contains("idle_end_s"));
        assert!(err(&["--policy", "null", "--log-queue=4097"]).contains("log_queue"));
        assert!(err(&["--policy", "null", "--robot", "a/b"]).contains("robot name"));
        assert!(err(&["--policy", "null", "--null-cameras", "0"]).contains("null_cameras"));
        assert!(err(&["--policy", "null", "--checkpoint", "x"]).contains("takes no --checkpoint"));
        assert!(err(&["--policy", "null", "--spin-us", "100001"]).contains("spin_us"));
        let c =
            ServeConfig::merge(&cli(&["--policy", "null", "--stats-every-s", "0"]), &none).unwrap();
        assert_eq!(c.stats_every_s, None);
        assert!(matches!(c.policy, PolicyChoice::Null { n_cams: 3, .. }));
    }

    #[test]
    fn openpi_options_need_the_listen_address() {
        let file: FileConfig = toml::from_str(
            "policy = \"null\"\nopenpi_max_connections = 2\n\
             [openpi_cameras]\ncam_high = \"cam0\"\n",
        )
        .unwrap();
        let e = ServeConfig::merge(&cli(&[]), &file)
            .unwrap_err()
            .to_string();
        assert!(e.contains("openpi_max_connections is given"), "{e}");
        let c = ServeConfig::merge(&cli(&["--openpi-listen", "8000"]), &file).unwrap();
        let o = c.openpi.unwrap();
        assert_eq!(o.listen.to_string(), "127.0.0.1:8000");
        assert_eq!((o.max_connections, o.max_message_bytes), (2, 64 << 20));
        assert_eq!(o.cameras["cam_high"], "cam0");
        let none = FileConfig::default();
        let err = |args: &[&str]| {
            let mut v = vec!["--policy", "null", "--openpi-listen", "127.0.0.1:0"];
            v.extend_from_slice(args);
            ServeConfig::merge(&cli(&v), &none).unwrap_err().to_string()
        };
        assert!(err(&["--openpi-max-connections", "0"]).contains("openpi_max_connections"));
        assert!(err(&["--openpi-max-message-mib", "0"]).contains("openpi_max_message_mib"));
        let e = ServeConfig::merge(&cli(&["--policy", "null", "--openpi-listen", "x"]), &none);
        assert!(e.unwrap_err().to_string().contains("HOST:PORT"));
        let off = ServeConfig::merge(&cli(&["--policy", "null"]), &none).unwrap();
        assert_eq!(off.openpi, None);
    }

    #[test]
    fn unknown_file_keys_are_refused() {
        let e = toml::from_str::<FileConfig>("max_velocty = 1.0").unwrap_err();
        assert!(e.to_string().contains("max_velocty"), "{e}");
    }
}
