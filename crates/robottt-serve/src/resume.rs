//! Crash-resume (docs/serve.md "Crash-resume"): everything the next action depends on, in
//! one file written atomically (write, fsync, rename) every N observations, so that a
//! daemon killed mid-episode and started again with the same `--state-dir` continues the
//! episode with the actions an uninterrupted run would have sent over the same
//! observations.
//!
//! ```text
//! magic b"RTTTRSM\0", version u32 = 1,
//! header_len u32, header (JSON: identity, the daemon's counters, the guard's last
//!   command, the noise generator, the episode log's file name),
//! policy_len u64, policy state (robottt::Policy::state: fast weights, history, steps),
//! sha256 of every byte before it (32 bytes)
//! ```

use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::{PolicyChoice, ServeConfig};
use crate::error::{Error, Result};

/// The file in the state folder.
pub const RESUME_FILE: &str = "resume.bin";
/// Largest resume file read, bytes (the policy state of the largest preset fits).
pub const MAX_RESUME_BYTES: u64 = 4 << 30;

const MAGIC: &[u8; 8] = b"RTTTRSM\0";
const VERSION: u32 = 1;
const MAX_HEADER: usize = 1 << 20;

/// What a resume file belongs to: a restart with anything else is refused, naming both.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    /// The checkpoint's path as given.
    pub checkpoint: String,
    /// sha256 of the checkpoint file, hex.
    pub checkpoint_sha256: String,
    /// The settings the actions depend on besides the checkpoint (seed, instruction,
    /// guard bounds, the URDF's sha256), one readable line.
    pub config: String,
}

impl Identity {
    /// The identity of `cfg`'s daemon: hashes the checkpoint and the URDF.
    pub fn of(cfg: &ServeConfig) -> Result<Self> {
        let PolicyChoice::Checkpoint(ckpt) = &cfg.policy else {
            return Err(Error::Config(
                "--state-dir needs a checkpoint: the null policy has no state to resume".into(),
            ));
        };
        let urdf = sha256_file(&cfg.urdf)?;
        Ok(Self {
            checkpoint: ckpt.display().to_string(),
            checkpoint_sha256: sha256_file(ckpt)?,
            config: format!(
                "seed={} instruction={:?} max_velocity={} max_gripper_step={} state_decay={} \
                 urdf_sha256={}",
                cfg.seed,
                cfg.instruction.as_deref().unwrap_or("<checkpoint's>"),
                cfg.max_velocity,
                cfg.max_gripper_step,
                cfg.state_decay,
                &urdf[..16],
            ),
        })
    }

    /// `Ok` when `self` (the file's) is `now` (this daemon's); else the refusal, naming both.
    pub fn check(&self, now: &Identity, file: &Path) -> Result<()> {
        let short = |h: &str| h.get(..12).unwrap_or(h).to_owned();
        if self.checkpoint_sha256 != now.checkpoint_sha256 {
            return Err(Error::Resume(format!(
                "{} was written for checkpoint {} (sha256 {}…), this daemon serves {} (sha256 \
                 {}…): start with another --state-dir, or delete the file to start afresh",
                file.display(),
                self.checkpoint,
                short(&self.checkpoint_sha256),
                now.checkpoint,
                short(&now.checkpoint_sha256)
            )));
        }
        if self.config != now.config {
            return Err(Error::Resume(format!(
                "{} was written with config [{}], this daemon runs with [{}]: start with \
                 another --state-dir, or delete the file to start afresh",
                file.display(),
                self.config,
                now.config
            )));
        }
        Ok(())
    }
}

/// The daemon's side of the state: its counters, the guard's last command and the
/// engine's noise generator and episode seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DaemonState {
    /// Episode number.
    pub episode: u64,
    /// Steps of the episode so far (logged or not).
    pub episode_steps: u64,
    /// The last accepted observation sequence number.
    pub last_seq: Option<u64>,
    /// The last action header's sequence number.
    pub action_seq: u64,
    /// The last applied command (row 0 of the last guarded chunk), as f32 bits.
    pub last_applied_bits: Option<Vec<u32>>,
    /// The episode's noise seed.
    pub episode_seed: u64,
    /// The noise generator: splitmix64 word and the spare normal's f64 bits.
    pub noise_bits: u64,
    /// See `noise_bits`.
    pub noise_spare_bits: Option<u64>,
    /// The episode log being written (file name in the log folder), if logging.
    pub log_file: Option<String>,
}

#[derive(Deserialize)]
struct Header {
    identity: Identity,
    daemon: DaemonState,
}

#[derive(Serialize)]
struct HeaderRef<'a> {
    identity: &'a Identity,
    daemon: &'a DaemonState,
}

/// One resume file's contents.
#[derive(Debug, Clone, PartialEq)]
pub struct ResumeState {
    /// What it belongs to.
    pub identity: Identity,
    /// The daemon's counters and generators.
    pub daemon: DaemonState,
    /// `robottt::Policy::state` bytes.
    pub policy: Vec<u8>,
}

impl ResumeState {
    /// The file's bytes (see the module docs).
    pub fn encode(&self) -> Result<Vec<u8>> {
        encode(&self.identity, &self.daemon, &self.policy)
    }

    /// Parses [`ResumeState::encode`]'s bytes; anything else is an error naming what.
    pub fn decode(bytes: &[u8]) -> Result<Self> {
        let bad = |what: &str| Error::Resume(format!("not a valid resume file: {what}"));
        if bytes.len() < 8 + 4 + 4 + 8 + 32 || &bytes[..8] != MAGIC {
            return Err(bad("bad magic or too short"));
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        if Sha256::digest(body).as_slice() != digest {
            return Err(bad("its sha256 does not match (damaged)"));
        }
        let u32_at =
            |at: usize| u32::from_le_bytes([body[at], body[at + 1], body[at + 2], body[at + 3]]);
        let version = u32_at(8);
        if version != VERSION {
            return Err(bad(&format!(
                "version {version}, this daemon reads {VERSION}"
            )));
        }
        let hlen = u32_at(12) as usize;
        if hlen > MAX_HEADER || 16 + hlen + 8 > body.len() {
            return Err(bad("header length out of bounds"));
        }
        let header: Header = serde_json::from_slice(&body[16..16 + hlen])
            .map_err(|e| bad(&format!("header: {e}")))?;
        let at = 16 + hlen;
        let mut len = [0u8; 8];
        len.copy_from_slice(&body[at..at + 8]);
        let plen = u64::from_le_bytes(len);
        if plen != (body.len() - at - 8) as u64 {
            return Err(bad("policy state length does not match the file"));
        }
        Ok(Self {
            identity: header.identity,
            daemon: header.daemon,
            policy: body[at + 8..].to_vec(),
        })
    }
}

/// What the writes have cost so far (crash-resume's price, docs/serve.md).
#[derive(Debug, Clone, Default)]
pub struct WriteStats {
    /// Files written.
    pub writes: u64,
    /// Writes that failed (serving goes on; see the report).
    pub errors: u64,
    /// States replaced by a newer one before the writer got to them.
    pub superseded: u64,
    /// Wall time of all writes (encode, write, fsync, rename), ns.
    pub total_ns: u64,
    /// The longest write, ns.
    pub max_ns: u64,
    /// Bytes of the last file.
    pub bytes: usize,
    /// The latest failure, taken by whoever reports it.
    pub error: Option<String>,
}

#[derive(Default)]
struct Slot {
    /// The daemon's side and the policy's state bytes (the writer adds the identity).
    next: Option<(DaemonState, Vec<u8>)>,
    busy: bool,
    stop: bool,
}

#[derive(Default)]
struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
    stats: Mutex<WriteStats>,
}

/// A resume file's bytes from its parts (see the module docs).
fn encode(identity: &Identity, daemon: &DaemonState, policy: &[u8]) -> Result<Vec<u8>> {
    let header = serde_json::to_vec(&HeaderRef { identity, daemon })
        .map_err(|e| Error::Resume(format!("encoding the header: {e}")))?;
    let mut out = Vec::with_capacity(60 + header.len() + policy.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&(policy.len() as u64).to_le_bytes());
    out.extend_from_slice(policy);
    let digest = Sha256::digest(&out);
    out.extend_from_slice(&digest);
    Ok(out)
}

/// The state folder of a run: where the file goes, how often, and its writer thread.
///
/// The serving loop hands over each state ([`ResumeWriter::submit`]: the policy's state
/// copied, nothing else) and goes on; the thread encodes, writes, fsyncs and renames. A
/// state handed over while the previous one is still being written waits in one slot,
/// where a newer state replaces it (counted): the file is always a whole, recent state.
pub struct ResumeWriter {
    /// `DIR/resume.bin`.
    pub path: PathBuf,
    /// This daemon's identity (written into every file).
    pub identity: Identity,
    /// Observations between writes.
    pub every: u64,
    /// Observations since the last write.
    pub since: u64,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for ResumeWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ResumeWriter")
            .field("path", &self.path)
            .field("every", &self.every)
            .finish_non_exhaustive()
    }
}

impl ResumeWriter {
    /// The writer of `cfg`'s state folder (created; its thread started), and the state
    /// found there, if any (checked against this daemon's identity).
    pub fn open(cfg: &ServeConfig, dir: &Path) -> Result<(Self, Option<ResumeState>)> {
        std::fs::create_dir_all(dir).map_err(|e| Error::file("create state dir", dir, e))?;
        let identity = Identity::of(cfg)?;
        let path = dir.join(RESUME_FILE);
        let previous = if path.is_file() {
            let bytes = crate::daemon::read_bounded(&path, MAX_RESUME_BYTES)?;
            let st = ResumeState::decode(&bytes).map_err(|e| match e {
                Error::Resume(m) => Error::Resume(format!("{}: {m}", path.display())),
                other => other,
            })?;
            st.identity.check(&identity, &path)?;
            Some(st)
        } else {
            None
        };
        Ok((Self::start(path, identity, cfg.state_every)?, previous))
    }

    /// A writer of `path` with its thread.
    pub fn start(path: PathBuf, identity: Identity, every: u64) -> Result<Self> {
        let shared = Arc::new(Shared::default());
        let (s, p, id) = (Arc::clone(&shared), path.clone(), identity.clone());
        let thread = std::thread::Builder::new()
            .name("robottt-resume".into())
            .spawn(move || write_loop(&s, &p, &id))
            .map_err(|e| Error::Resume(format!("cannot start the writer thread: {e}")))?;
        Ok(Self {
            path,
            identity,
            every: every.max(1),
            since: 0,
            shared,
            thread: Some(thread),
        })
    }

    /// Hands the daemon's state and the policy's (`Policy::state` bytes) to the writer
    /// thread, which adds this writer's identity (never waits for a write).
    pub fn submit(&mut self, daemon: DaemonState, policy: Vec<u8>) {
        self.since = 0;
        let mut slot = lock(&self.shared.slot);
        if slot.next.replace((daemon, policy)).is_some() {
            lock(&self.shared.stats).superseded += 1;
        }
        drop(slot);
        self.shared.wake.notify_all();
    }

    /// Waits until every state handed over is written (or failed).
    pub fn flush(&self) {
        let mut slot = lock(&self.shared.slot);
        while slot.next.is_some() || slot.busy {
            slot = self
                .shared
                .wake
                .wait(slot)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    /// The latest write failure, once.
    pub fn take_error(&self) -> Option<String> {
        lock(&self.shared.stats).error.take()
    }

    /// The writes so far.
    pub fn stats(&self) -> WriteStats {
        lock(&self.shared.stats).clone()
    }

    /// The summary line of the writes so far.
    pub fn summary(&self) -> String {
        let s = self.stats();
        let mean = s.total_ns.checked_div(s.writes).unwrap_or(0);
        format!(
            "resume file {}: {} writes of {} bytes, mean {} µs, max {} µs, {} superseded, {} \
             failed",
            self.path.display(),
            s.writes,
            s.bytes,
            mean / 1_000,
            s.max_ns / 1_000,
            s.superseded,
            s.errors
        )
    }
}

impl Drop for ResumeWriter {
    /// Writes what was handed over, then stops the thread.
    fn drop(&mut self) {
        lock(&self.shared.slot).stop = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn write_loop(shared: &Shared, path: &Path, identity: &Identity) {
    loop {
        let state = {
            let mut slot = lock(&shared.slot);
            while slot.next.is_none() && !slot.stop {
                slot = shared
                    .wake
                    .wait(slot)
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
            }
            match slot.next.take() {
                Some(st) => {
                    slot.busy = true;
                    st
                }
                None => return,
            }
        };
        let t0 = std::time::Instant::now();
        let (daemon, policy) = state;
        let result = encode(identity, &daemon, &policy)
            .and_then(|b| crate::daemon::write_atomic(path, &b).map(|()| b.len()));
        let ns = t0.elapsed().as_nanos() as u64;
        {
            let mut s = lock(&shared.stats);
            match result {
                Ok(n) => {
                    s.writes += 1;
                    s.bytes = n;
                    s.total_ns += ns;
                    s.max_ns = s.max_ns.max(ns);
                }
                Err(e) => {
                    s.errors += 1;
                    s.error = Some(e.to_string());
                }
            }
        }
        lock(&shared.slot).busy = false;
        shared.wake.notify_all();
    }
}

fn sha256_file(path: &Path) -> Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| Error::file("read", path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::file("read", path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> ResumeState {
        ResumeState {
            identity: Identity {
                checkpoint: "a.safetensors".into(),
                checkpoint_sha256: "ab".repeat(32),
                config: "seed=0".into(),
            },
            daemon: DaemonState {
                episode: 3,
                episode_steps: 41,
                last_seq: Some(41),
                action_seq: 120,
                last_applied_bits: Some(vec![0.25f32.to_bits(), (-1.5f32).to_bits()]),
                episode_seed: 7,
                noise_bits: u64::MAX - 5,
                noise_spare_bits: Some((-0.3f64).to_bits()),
                log_file: Some("r-1-2-ep00003.mcap".into()),
            },
            policy: (0..=255u8).collect(),
        }
    }

    #[test]
    fn round_trip_and_every_damage_is_refused() {
        let s = state();
        let bytes = s.encode().unwrap();
        assert_eq!(ResumeState::decode(&bytes).unwrap(), s);
        // Every truncation and every single bit flip is refused, none panics.
        for n in 0..bytes.len() {
            assert!(
                ResumeState::decode(&bytes[..n]).is_err(),
                "truncated at {n}"
            );
        }
        for i in (0..bytes.len()).step_by(7) {
            let mut b = bytes.clone();
            b[i] ^= 0x10;
            assert!(ResumeState::decode(&b).is_err(), "flip at {i}");
        }
    }

    #[test]
    fn another_checkpoint_or_config_is_refused_naming_both() {
        let a = state().identity;
        let mut b = a.clone();
        b.checkpoint = "b.safetensors".into();
        b.checkpoint_sha256 = "cd".repeat(32);
        let e = a
            .check(&b, Path::new("s/resume.bin"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("a.safetensors") && e.contains("b.safetensors"),
            "{e}"
        );
        assert!(
            e.contains("abababababab") && e.contains("cdcdcdcdcdcd"),
            "{e}"
        );
        let mut c = a.clone();
        c.config = "seed=1".into();
        let e = a
            .check(&c, Path::new("s/resume.bin"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("[seed=0]") && e.contains("[seed=1]"), "{e}");
        a.check(&a.clone(), Path::new("x")).unwrap();
    }

    #[test]
    fn the_writer_thread_writes_the_latest_state_whole() {
        let dir = std::env::temp_dir().join(format!("robottt-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(RESUME_FILE);
        let mut w = ResumeWriter::start(path.clone(), state().identity, 1).unwrap();
        let mut last = state();
        for step in 0..50 {
            last.daemon.episode_steps = step;
            w.submit(last.daemon.clone(), last.policy.clone());
        }
        w.flush();
        let got = ResumeState::decode(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(got, last, "the last state handed over is the one on disk");
        let s = w.stats();
        assert_eq!(s.writes + s.superseded, 50);
        assert_eq!(s.errors, 0);
        assert!(w.summary().contains("0 failed"));
        // A folder that vanished: the failure is counted and reported, nothing panics.
        drop(w);
        std::fs::remove_dir_all(&dir).unwrap();
        let mut w = ResumeWriter::start(path, state().identity, 1).unwrap();
        let st = state();
        w.submit(st.daemon, st.policy);
        w.flush();
        assert_eq!(w.stats().errors, 1);
        assert!(w.take_error().unwrap().contains("resume.bin"));
    }
}
