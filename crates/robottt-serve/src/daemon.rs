//! The daemon's state and what it does with one observation or one control request,
//! apart from the transport (so it is tested without shared memory; [`crate::run`]
//! wires it to iceoryx2).
//!
//! Per observation: validate (header bounds, sizes against the policy, finite state,
//! known flags; then sequence order and staleness on the injected clock), step the
//! policy, guard the chunk (URDF joint limits, per-step velocity limit), publish, then
//! queue the step for the log. Anything wrong gives a hold chunk with a reason code;
//! nothing an observation carries can stop the daemon.

use std::io::Write;
use std::path::Path;

use robot_io::clock::Clock;
use robot_io::guard::ActionGuard;
use robot_io::payload::{
    ActionHeader, Command, ControlRequest, ControlResponse, ObservationHeader, ObservationSpec,
    Reason, STATUS_HOLD, STATUS_OK,
};

use crate::engine::{Engine, Images, Shape};
use crate::error::{Error, Result};
use crate::logger::{Logger, StepLog};
use crate::resume::{DaemonState, ResumeState, ResumeWriter};
use crate::stats::Counters;

/// `ControlResponse::status` of a command that failed (see its message).
pub const CONTROL_FAILED: u32 = 1;

/// Largest snapshot file `restore` reads, bytes.
pub const MAX_SNAPSHOT_BYTES: u64 = 4 << 30;

/// How an answer is published: header and chunk (`horizon × action_dim` values, or
/// empty for a hold without a target).
pub type Publish<'a> = dyn FnMut(&ActionHeader, &[f32]) -> Result<()> + 'a;

/// The serving state.
pub struct Daemon<C: Clock> {
    engine: Engine,
    shape: Shape,
    guard: ActionGuard,
    clock: C,
    stale_ns: Option<u64>,
    logger: Option<Logger>,
    episode: u64,
    episode_steps: u64,
    last_seq: Option<u64>,
    last_applied: Option<Vec<f32>>,
    /// Guard row 0 from the observed state rather than the last applied command.
    guard_from_state: bool,
    action_seq: u64,
    counters: Counters,
    raw: Vec<f32>,
    guarded: Vec<f32>,
    hold: Vec<f32>,
    last_error: Option<String>,
    resume: Option<ResumeWriter>,
    /// The episode's instruction went to the logger with a step of this run already.
    instruction_logged: bool,
}

impl<C: Clock> Daemon<C> {
    /// A daemon serving `engine` through `guard`; `logger` is `None` without a log dir.
    pub fn new(
        engine: Engine,
        guard: ActionGuard,
        clock: C,
        stale_ns: Option<u64>,
        logger: Option<Logger>,
    ) -> Result<Self> {
        let shape = engine.shape();
        if shape.action_dim != guard.layout().len() {
            return Err(Error::Mismatch(format!(
                "the policy's action_dim is {}, the robot's action layout has {} dimensions",
                shape.action_dim,
                guard.layout().len()
            )));
        }
        if shape.camera_names.len() != shape.spec.n_cams as usize {
            return Err(Error::Mismatch(format!(
                "{} camera names for {} cameras",
                shape.camera_names.len(),
                shape.spec.n_cams
            )));
        }
        let n = shape.horizon * shape.action_dim;
        Ok(Self {
            engine,
            shape,
            guard,
            clock,
            stale_ns,
            logger,
            episode: 0,
            episode_steps: 0,
            last_seq: None,
            last_applied: None,
            guard_from_state: false,
            action_seq: 0,
            counters: Counters::default(),
            raw: vec![0.0; n],
            guarded: vec![0.0; n],
            hold: Vec::with_capacity(n),
            last_error: None,
            resume: None,
            instruction_logged: false,
        })
    }

    /// The shapes served.
    pub fn shape(&self) -> &Shape {
        &self.shape
    }

    /// The counters.
    pub fn counters(&mut self) -> &mut Counters {
        &mut self.counters
    }

    /// The current episode number (0 at start, +1 per reset or `is_first` restart).
    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// The logger, if logging.
    pub fn logger(&self) -> Option<&Logger> {
        self.logger.as_ref()
    }

    /// The latest policy, publish, control or resume-file error, taken by whoever
    /// reports it.
    pub fn take_error(&mut self) -> Option<String> {
        self.last_error.take().or_else(|| {
            self.resume
                .as_ref()
                .and_then(ResumeWriter::take_error)
                .map(|e| format!("crash-resume file: {e}"))
        })
    }

    /// The instruction of the steps.
    pub fn instruction(&self) -> &str {
        self.engine.instruction()
    }

    /// Sets the instruction of the following steps (logged in the next episode file's
    /// metadata): an openpi episode's prompt.
    pub fn set_instruction(&mut self, text: &str) {
        self.engine.set_instruction(text);
    }

    /// Guards each chunk's row 0 from the observed state (where the robot is) instead of
    /// the last applied command: for clients that execute a chunk open loop between
    /// requests (openpi's), whose last command is not the last chunk's row 0
    /// (docs/robots.md "openpi clients").
    pub fn set_guard_from_state(&mut self, on: bool) {
        self.guard_from_state = on;
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    fn spec_for(&self, h: &ObservationHeader) -> ObservationSpec {
        // A context-only observation carries no state: state_dim 0 is accepted.
        if h.context_only() && h.state_dim == 0 {
            ObservationSpec {
                state_dim: 0,
                ..self.shape.spec
            }
        } else {
            self.shape.spec
        }
    }

    fn check(&mut self, h: &ObservationHeader, payload_len: usize) -> Result<(), Reason> {
        h.validate(payload_len, &self.spec_for(h))?;
        if !h.is_first() && self.last_seq.is_some_and(|last| h.seq <= last) {
            return Err(Reason::OutOfOrder);
        }
        self.last_seq = Some(h.seq);
        if let Some(max) = self.stale_ns
            && h.is_stale(&self.clock, max)
        {
            return Err(Reason::Stale);
        }
        Ok(())
    }

    /// The hold target: the last applied command, else the observed state (when it is a
    /// finite action-sized vector) inside the position limits; `None` without either.
    fn hold_target(&self, h: &ObservationHeader) -> Option<Vec<f32>> {
        if let Some(a) = &self.last_applied {
            return Some(a.clone());
        }
        let s = h.state();
        if s.len() != self.shape.action_dim || s.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let mut target = s.to_vec();
        self.guard.apply(&mut target, None).ok()?;
        Some(target)
    }

    /// Steps of the current episode so far.
    pub fn episode_steps(&self) -> u64 {
        self.episode_steps
    }

    /// Ends the current episode because its client went silent (`--idle-end-s`): its log
    /// file is finished (outcome unknown) and the next observation starts the next
    /// episode's file. Returns the ended episode's number and steps, if it had any.
    pub fn end_idle_episode(&mut self) -> Option<(u64, u64)> {
        if self.episode_steps == 0 {
            return None;
        }
        let ended = (self.episode, self.episode_steps);
        self.new_episode();
        self.last_seq = None;
        self.write_resume();
        Some(ended)
    }

    /// The instruction for the logger with the first logged step of an episode (the one
    /// that opens its file); `None` after it, so steady serving does not copy it per step.
    fn file_instruction(&mut self) -> Option<String> {
        if self.instruction_logged {
            return None;
        }
        self.instruction_logged = true;
        Some(self.engine.instruction().to_owned())
    }

    fn new_episode(&mut self) {
        self.instruction_logged = false;
        if self.episode_steps > 0 {
            if let Some(l) = &self.logger {
                l.end_episode(self.episode);
            }
            self.episode += 1;
            self.episode_steps = 0;
        }
        self.last_applied = None;
    }

    fn header(
        &mut self,
        h: &ObservationHeader,
        status: u32,
        reason: Reason,
        n: usize,
    ) -> ActionHeader {
        self.action_seq += 1;
        let (horizon, action_dim) = if n == 0 {
            (0, 0)
        } else {
            (self.shape.horizon as u32, self.shape.action_dim as u32)
        };
        ActionHeader {
            seq: self.action_seq,
            observation_seq: h.seq,
            latency_ns: 0,
            status,
            reason: reason.code(),
            horizon,
            action_dim,
        }
    }

    fn publish(
        &mut self,
        mut header: ActionHeader,
        t_recv: u64,
        chunk: &[f32],
        publish: &mut Publish<'_>,
    ) -> u64 {
        let latency = self.clock.now_ns().saturating_sub(t_recv);
        header.latency_ns = latency;
        if let Err(e) = publish(&header, chunk) {
            self.counters.publish_errors += 1;
            self.last_error = Some(format!("publishing action {}: {e}", header.seq));
        }
        latency
    }

    /// Answers with a hold (`reason`, or `Ok` for a context-only step) whose chunk
    /// repeats the hold target.
    fn answer_hold(
        &mut self,
        h: &ObservationHeader,
        reason: Reason,
        t_recv: u64,
        publish: &mut Publish<'_>,
    ) {
        let mut hold = std::mem::take(&mut self.hold);
        hold.clear();
        if let Some(t) = self.hold_target(h) {
            for _ in 0..self.shape.horizon {
                hold.extend_from_slice(&t);
            }
        }
        let header = self.header(h, STATUS_HOLD, reason, hold.len());
        let latency = self.publish(header, t_recv, &hold, publish);
        self.hold = hold;
        self.counters.latency(latency, false);
        if reason != Reason::Ok {
            self.counters.hold(reason);
        }
    }

    fn log(&mut self, step: StepLog) {
        if let Some(l) = &self.logger {
            l.log(step);
        }
        self.episode_steps += 1;
    }

    fn image_buffer(&self, images: Images<'_>) -> Vec<u8> {
        let mut b = self
            .logger
            .as_ref()
            .map(Logger::image_buffer)
            .unwrap_or_default();
        images.extend_into(&mut b);
        b
    }

    /// Serves one observation received at `t_recv` (ns on the daemon's clock): exactly
    /// one answer goes to `publish`; then, with crash-resume on, the resume file is
    /// written when it is due (after the answer: the write is not on the latency path).
    pub fn handle_observation(
        &mut self,
        h: &ObservationHeader,
        images: Images<'_>,
        t_recv: u64,
        publish: &mut Publish<'_>,
    ) {
        self.serve_observation(h, images, t_recv, publish);
        if let Some(r) = &mut self.resume {
            r.since += 1;
            if r.since >= r.every {
                self.write_resume();
            }
        }
    }

    /// Whether `h` may be answered with [`Reason::Skipped`] when a newer observation is
    /// already waiting: an acting one that starts nothing. A context-only observation
    /// (each frame feeds the memory) and an episode's first are always stepped.
    pub fn skippable(h: &ObservationHeader) -> bool {
        !h.is_first() && !h.context_only()
    }

    /// Answers `h` with a hold whose reason is [`Reason::Skipped`], without a step: a
    /// newer observation was waiting (the daemon serves the newest). Counted per reason.
    pub fn skip_observation(
        &mut self,
        h: &ObservationHeader,
        t_recv: u64,
        publish: &mut Publish<'_>,
    ) {
        self.counters.observations += 1;
        if !h.is_first() && self.last_seq.is_some_and(|last| h.seq <= last) {
            self.answer_hold(h, Reason::OutOfOrder, t_recv, publish);
            return;
        }
        self.last_seq = Some(h.seq);
        self.answer_hold(h, Reason::Skipped, t_recv, publish);
    }

    fn serve_observation(
        &mut self,
        h: &ObservationHeader,
        payload: Images<'_>,
        t_recv: u64,
        publish: &mut Publish<'_>,
    ) {
        self.counters.observations += 1;
        let len = payload.payload_len(self.shape.spec.n_cams as usize);
        if let Err(reason) = self.check(h, len) {
            self.answer_hold(h, reason, t_recv, publish);
            return;
        }
        if h.is_first() {
            self.new_episode();
        }
        if h.context_only() {
            if let Err(e) = self.engine.observe_context(payload, h.is_first()) {
                self.last_error = Some(format!("observation {}: {e}", h.seq));
                self.answer_hold(h, Reason::PolicyError, t_recv, publish);
                return;
            }
            self.counters.context_steps += 1;
            self.answer_hold(h, Reason::Ok, t_recv, publish);
            if self.logger.is_some() {
                let step = StepLog {
                    episode: self.episode,
                    stamp_ns: t_recv,
                    state: vec![0.0; self.shape.spec.state_dim as usize],
                    images: self.image_buffer(payload),
                    is_first: h.is_first(),
                    context_only: true,
                    seed: self.engine.episode_seed(),
                    instruction: self.file_instruction(),
                    ..StepLog::default()
                };
                self.log(step);
            } else {
                self.episode_steps += 1;
            }
            return;
        }
        let state = h.state();
        if let Err(e) = self
            .engine
            .step(payload, state, h.is_first(), &mut self.raw)
        {
            self.last_error = Some(format!("observation {}: {e}", h.seq));
            self.answer_hold(h, Reason::PolicyError, t_recv, publish);
            return;
        }
        self.guarded.copy_from_slice(&self.raw);
        let a = self.shape.action_dim;
        let from_state = (state.len() == a && state.iter().all(|v| v.is_finite())).then_some(state);
        let previous = if self.guard_from_state {
            from_state.or(self.last_applied.as_deref())
        } else {
            self.last_applied.as_deref().or(from_state)
        };
        match self.guard.apply_chunk(&mut self.guarded, previous) {
            Ok(report) if !report.is_clean() => {
                self.counters.clamped_steps += 1;
                self.counters.clamped_values += report.clamps.len() as u64;
                self.counters.max_clamp = self.counters.max_clamp.max(report.max_amount());
            }
            Ok(_) => {}
            Err(e) => {
                // Shapes were checked at start; refuse to send an unguarded chunk anyway.
                self.last_error = Some(format!("guard: {e}"));
                self.answer_hold(h, Reason::PolicyError, t_recv, publish);
                return;
            }
        }
        let header = self.header(h, STATUS_OK, Reason::Ok, self.guarded.len());
        let guarded = std::mem::take(&mut self.guarded);
        let latency = self.publish(header, t_recv, &guarded, publish);
        self.guarded = guarded;
        self.counters.steps += 1;
        self.counters.latency(latency, true);
        let applied = self.guarded[..a].to_vec();
        self.last_applied = Some(applied.clone());
        if self.logger.is_some() {
            let step = StepLog {
                episode: self.episode,
                stamp_ns: t_recv,
                state: state.to_vec(),
                images: self.image_buffer(payload),
                chunk: Some(self.raw.clone()),
                applied: Some(applied),
                is_first: h.is_first(),
                context_only: false,
                latency_ns: Some(latency),
                seed: self.engine.episode_seed(),
                instruction: self.file_instruction(),
            };
            self.log(step);
        } else {
            self.episode_steps += 1;
        }
    }

    /// Reset: the policy back to W0 with `seed` (`None`: the daemon's `--seed`) as the
    /// episode's noise seed, a new episode (and log file), the sequence order and the
    /// guard's previous command forgotten.
    pub fn reset(&mut self, seed: Option<u64>) -> Result<()> {
        self.engine.reset(seed)?;
        self.new_episode();
        self.last_seq = None;
        self.write_resume();
        Ok(())
    }

    /// Turns crash-resume on (docs/serve.md "Crash-resume"): continues from `previous`
    /// when given (the state a killed daemon left in the same folder, already checked
    /// against this one's checkpoint and config) and writes the file from now on. Returns
    /// the line that says what was resumed.
    pub fn enable_resume(
        &mut self,
        writer: ResumeWriter,
        previous: Option<ResumeState>,
    ) -> Result<String> {
        let line = match previous {
            None => format!("crash-resume on, {} (a new file)", writer.path.display()),
            Some(st) => {
                self.engine.restore(&st.policy)?;
                let d = &st.daemon;
                self.engine.set_noise(
                    d.episode_seed,
                    d.noise_bits,
                    d.noise_spare_bits.map(f64::from_bits),
                );
                self.episode = d.episode;
                self.episode_steps = d.episode_steps;
                self.last_seq = d.last_seq;
                self.action_seq = d.action_seq;
                self.last_applied = d
                    .last_applied_bits
                    .as_ref()
                    .map(|b| b.iter().map(|&x| f32::from_bits(x)).collect());
                if self
                    .last_applied
                    .as_ref()
                    .is_some_and(|a| a.len() != self.shape.action_dim)
                {
                    return Err(Error::Resume(format!(
                        "{}: the last command has the wrong dimension",
                        writer.path.display()
                    )));
                }
                format!(
                    "resumed from {}: episode {} at step {} (last observation seq {}), \
                     context {} steps",
                    writer.path.display(),
                    d.episode,
                    d.episode_steps,
                    d.last_seq.map_or("-".into(), |s| s.to_string()),
                    self.engine.context_len()
                )
            }
        };
        self.resume = Some(writer);
        self.write_resume();
        Ok(line)
    }

    /// The daemon's side of the resume file and the policy's state bytes.
    fn resume_parts(&self) -> Result<(DaemonState, Vec<u8>)> {
        let (episode_seed, (noise_bits, spare)) = self
            .engine
            .noise()
            .ok_or_else(|| Error::Resume("the null policy has no state to resume".into()))?;
        let log_file = self.logger.as_ref().and_then(|l| {
            l.episode_path(self.episode)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
        });
        let daemon = DaemonState {
            episode: self.episode,
            episode_steps: self.episode_steps,
            last_seq: self.last_seq,
            action_seq: self.action_seq,
            last_applied_bits: self
                .last_applied
                .as_ref()
                .map(|a| a.iter().map(|v| v.to_bits()).collect()),
            episode_seed,
            noise_bits,
            noise_spare_bits: spare.map(f64::to_bits),
            log_file,
        };
        Ok((daemon, self.engine.snapshot()?))
    }

    /// Hands the current state to the resume writer (a copy of the policy's state; the
    /// thread encodes and writes it). A failure is reported, never fatal: the robot is
    /// served either way.
    fn write_resume(&mut self) {
        if self.resume.is_none() {
            return;
        }
        match self.resume_parts() {
            Ok((daemon, policy)) => {
                if let Some(r) = &mut self.resume {
                    r.submit(daemon, policy);
                }
            }
            Err(e) => self.last_error = Some(format!("crash-resume file: {e}")),
        }
    }

    /// Writes the last state and waits for it, stops the writer; its summary line.
    pub fn finish_resume(&mut self) -> Option<String> {
        self.resume.as_ref()?;
        self.write_resume();
        let r = self.resume.take()?;
        r.flush();
        Some(r.summary())
    }

    fn control(&mut self, req: &ControlRequest) -> Result<String> {
        let command = req
            .command()
            .ok_or_else(|| Error::Control(format!("unknown command code {}", req.command)))?;
        let path = || {
            req.path()
                .filter(|p| !p.is_empty())
                .map(Path::new)
                .ok_or_else(|| Error::Control("the request has no valid UTF-8 path".into()))
        };
        let seed = req
            .seed()
            .map_err(|bits| Error::Control(format!("unknown control flag bits {bits:#x}")))?;
        if seed.is_some() && command != Command::Reset {
            return Err(Error::Control(format!(
                "a seed is for reset only, not {command:?}"
            )));
        }
        match command {
            Command::Reset => {
                self.reset(seed)?;
                Ok(match seed {
                    Some(s) => format!("reset; episode {}, seed {s}", self.episode),
                    None => format!("reset; episode {}", self.episode),
                })
            }
            Command::LoadContext => {
                let p = path()?;
                let n = self.engine.load_context(p)?;
                Ok(format!("fed {n} context steps from {}", p.display()))
            }
            Command::Snapshot => {
                let p = path()?;
                let bytes = self.engine.snapshot()?;
                write_atomic(p, &bytes)?;
                Ok(format!("wrote {} bytes to {}", bytes.len(), p.display()))
            }
            Command::Restore => {
                let p = path()?;
                let bytes = read_bounded(p, MAX_SNAPSHOT_BYTES)?;
                self.engine.restore(&bytes)?;
                Ok(format!(
                    "restored {} bytes from {}",
                    bytes.len(),
                    p.display()
                ))
            }
            Command::Stats => Ok(self.stats_json()),
        }
    }

    /// Answers a control request (never fails: an error is `status` 1 and a message).
    pub fn handle_control(&mut self, req: &ControlRequest) -> ControlResponse {
        let result = self.control(req);
        let mut r = ControlResponse {
            command: req.command,
            status: if result.is_ok() { 0 } else { CONTROL_FAILED },
            context_len: self.engine.context_len(),
            steps: self.counters.observations,
            holds: self.counters.holds(),
            last_latency_ns: self.counters.last_latency_ns,
            max_latency_ns: self.counters.max_latency_ns,
            ..ControlResponse::default()
        };
        match result {
            Ok(m) => r.set_message(&m),
            Err(e) => {
                r.set_message(&e.to_string());
                self.last_error = Some(format!("control: {e}"));
            }
        }
        r
    }

    /// The `stats` message: compact JSON (fits the response's 256 bytes).
    pub fn stats_json(&mut self) -> String {
        let [p50, p99] = self
            .counters
            .latency
            .quantiles([0.5, 0.99])
            .unwrap_or([0, 0]);
        let (written, dropped) = self.log_counts();
        serde_json::json!({
            "kind": self.engine.kind(),
            "ep": self.episode,
            "ok": self.counters.steps,
            "ctx": self.counters.context_steps,
            "clamped": self.counters.clamped_steps,
            "clamped_values": self.counters.clamped_values,
            "log_written": written,
            "log_dropped": dropped,
            "p50_ns": p50,
            "p99_ns": p99,
        })
        .to_string()
    }

    /// Log records written and dropped so far.
    pub fn log_counts(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering::Relaxed;
        self.logger.as_ref().map_or((0, 0), |l| {
            let c = l.counters();
            (c.written.load(Relaxed), c.dropped.load(Relaxed))
        })
    }

    /// Writes the resume file (if on), finishes the log (outcome unknown) and stops its
    /// thread.
    pub fn shutdown(mut self) -> Result<()> {
        self.finish_resume();
        match self.logger.take() {
            Some(l) => l.shutdown(),
            None => Ok(()),
        }
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename, so a crash never
/// leaves half a snapshot under the name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::file("write", path, e)
    })
}

/// Reads a file of at most `max` bytes.
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>> {
    let len = std::fs::metadata(path)
        .map_err(|e| Error::file("read", path, e))?
        .len();
    if len > max {
        return Err(Error::file(
            "read",
            path,
            format!("it is {len} bytes, over the limit of {max}"),
        ));
    }
    std::fs::read(path).map_err(|e| Error::file("read", path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_io::clock::ManualClock;
    use robot_io::payload::{FLAG_CONTEXT_ONLY, FLAG_IS_FIRST};
    use robot_io::robot::{ActionLayout, RobotModel};

    const URDF: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/yam_bimanual.urdf"
    );

    fn daemon(stale_ns: Option<u64>) -> Daemon<ManualClock> {
        let layout =
            ActionLayout::yam_bimanual(&RobotModel::from_urdf_file(URDF).unwrap()).unwrap();
        let guard = ActionGuard::new(layout, vec![0.1; 14]).unwrap();
        let engine = Engine::null(Shape {
            spec: ObservationSpec {
                state_dim: 14,
                n_cams: 1,
                height: 2,
                width: 2,
            },
            horizon: 3,
            action_dim: 14,
            camera_names: vec!["cam0".into()],
        });
        Daemon::new(engine, guard, ManualClock::new(1_000_000), stale_ns, None).unwrap()
    }

    fn obs(seq: u64, stamp_ns: u64, flags: u32) -> ObservationHeader {
        let spec = ObservationSpec {
            state_dim: 14,
            n_cams: 1,
            height: 2,
            width: 2,
        };
        let mut h = ObservationHeader::new(seq, stamp_ns, &[0.5; 14], &spec).unwrap();
        h.flags = flags;
        h
    }

    fn answer(
        d: &mut Daemon<ManualClock>,
        h: &ObservationHeader,
        len: usize,
    ) -> (ActionHeader, Vec<f32>) {
        let mut got = Vec::new();
        let mut publish = |a: &ActionHeader, c: &[f32]| {
            got.push((*a, c.to_vec()));
            Ok(())
        };
        let t = d.clock().now_ns();
        d.handle_observation(h, Images::Packed(&vec![0u8; len]), t, &mut publish);
        assert_eq!(got.len(), 1, "exactly one answer per observation");
        got.remove(0)
    }

    #[test]
    fn staleness_and_order_use_the_injected_clock() {
        let mut d = daemon(Some(1000));
        let (a, chunk) = answer(&mut d, &obs(1, 1_000_000, FLAG_IS_FIRST), 12);
        assert_eq!((a.status, a.observation_seq), (STATUS_OK, 1));
        assert_eq!(chunk, [0.5f32; 14].repeat(3));
        d.clock().advance(1001);
        let (a, chunk) = answer(&mut d, &obs(2, 1_000_000, 0), 12);
        assert_eq!((a.status, a.reason), (STATUS_HOLD, Reason::Stale.code()));
        assert_eq!(
            chunk,
            [0.5f32; 14].repeat(3),
            "hold at the last applied command"
        );
        let now = d.clock().now_ns();
        let (a, _) = answer(&mut d, &obs(2, now, 0), 12);
        assert_eq!(a.reason, Reason::OutOfOrder.code());
        // A new episode may restart the numbering.
        let (a, _) = answer(&mut d, &obs(1, now, FLAG_IS_FIRST), 12);
        assert_eq!(a.status, STATUS_OK);
        assert_eq!(d.counters().holds(), 2);
        assert_eq!(d.episode(), 1);
    }

    #[test]
    fn context_only_advances_without_an_action() {
        let mut d = daemon(None);
        let mut h = obs(1, 0, FLAG_CONTEXT_ONLY | FLAG_IS_FIRST);
        h.state_dim = 0; // a context-only observation may carry no state
        let (a, chunk) = answer(&mut d, &h, 12);
        assert_eq!((a.status, a.reason), (STATUS_HOLD, 0));
        assert!(
            chunk.is_empty(),
            "no command applied yet, no state: no hold target"
        );
        assert_eq!(d.counters().context_steps, 1);
        assert_eq!(d.counters().holds(), 0);
        let (a, _) = answer(&mut d, &obs(2, 0, 0), 12);
        assert_eq!(a.status, STATUS_OK);
        let r = d.handle_control(&ControlRequest::new(Command::Stats, "").unwrap());
        assert_eq!((r.status, r.context_len, r.steps), (0, 2, 2));
        let r = d.handle_control(&ControlRequest::new(Command::Reset, "").unwrap());
        assert_eq!((r.status, r.context_len), (0, 0));
        let mut bad = ControlRequest::new(Command::Restore, "").unwrap();
        assert_eq!(d.handle_control(&bad).status, CONTROL_FAILED);
        bad.command = 42;
        let r = d.handle_control(&bad);
        assert_eq!(r.status, CONTROL_FAILED);
        assert!(r.message().unwrap().contains("unknown command code 42"));
    }

    #[test]
    fn a_seed_is_read_only_on_reset_and_bad_flags_are_refused() {
        let mut d = daemon(None);
        let r = d.handle_control(&ControlRequest::reset(Some(9)));
        assert_eq!(r.status, 0);
        assert!(r.message().unwrap().contains("seed 9"));
        let mut bad = ControlRequest::reset(Some(9));
        bad.flags = u32::MAX;
        let r = d.handle_control(&bad);
        assert_eq!(r.status, CONTROL_FAILED);
        assert!(r.message().unwrap().contains("unknown control flag bits"));
        let mut bad = ControlRequest::new(Command::Snapshot, "/tmp/x").unwrap();
        bad.flags = robot_io::payload::CONTROL_FLAG_SEED;
        let r = d.handle_control(&bad);
        assert_eq!(r.status, CONTROL_FAILED);
        assert!(r.message().unwrap().contains("reset only"));
    }

    #[test]
    fn stats_message_fits_even_with_huge_counters() {
        let mut d = daemon(None);
        let c = d.counters();
        c.steps = u64::MAX;
        c.context_steps = u64::MAX;
        c.clamped_steps = u64::MAX;
        c.clamped_values = u64::MAX;
        c.latency.push(u64::MAX);
        d.episode = u64::MAX;
        let s = d.stats_json();
        assert!(
            s.len() <= robot_io::payload::TEXT_CAPACITY,
            "{} bytes: {s}",
            s.len()
        );
        let v: serde_json::Value = serde_json::from_str(&s).unwrap();
        assert_eq!(v["ok"], u64::MAX);
    }

    #[test]
    fn row_0_is_guarded_from_the_state_when_asked() {
        let mut d = daemon(None);
        let (_, chunk) = answer(&mut d, &obs(1, 0, FLAG_IS_FIRST), 12);
        assert_eq!(chunk[..14], [0.5; 14]);
        // The null policy answers the state; 0.8 is 0.3 away from the last command (0.5):
        // limited to 0.1 from it by default, free from the state when asked.
        let mut far = obs(2, 0, 0);
        far.state[..14].fill(0.8);
        let (_, chunk) = answer(&mut d, &far, 12);
        assert!((chunk[0] - 0.6).abs() < 1e-6, "{}", chunk[0]);
        d.set_guard_from_state(true);
        far.seq = 3;
        let (_, chunk) = answer(&mut d, &far, 12);
        assert_eq!(chunk[0], 0.8);
    }

    #[test]
    fn a_skipped_observation_is_answered_with_a_hold_and_counted() {
        let mut d = daemon(None);
        let (a, chunk) = answer(&mut d, &obs(1, 0, FLAG_IS_FIRST), 12);
        assert_eq!(a.status, STATUS_OK);
        let mut got = Vec::new();
        let mut publish = |a: &ActionHeader, c: &[f32]| {
            got.push((*a, c.to_vec()));
            Ok(())
        };
        let (first, ctx) = (obs(2, 0, FLAG_IS_FIRST), obs(2, 0, FLAG_CONTEXT_ONLY));
        assert!(!Daemon::<ManualClock>::skippable(&first));
        assert!(!Daemon::<ManualClock>::skippable(&ctx));
        let late = obs(2, 0, 0);
        assert!(Daemon::<ManualClock>::skippable(&late));
        d.skip_observation(&late, 0, &mut publish);
        // An older one after it is out of order, still answered.
        d.skip_observation(&obs(2, 0, 0), 0, &mut publish);
        assert_eq!(got.len(), 2);
        assert_eq!(
            (got[0].0.status, got[0].0.reason),
            (STATUS_HOLD, Reason::Skipped.code())
        );
        assert_eq!(got[0].1, chunk, "held at the last applied command");
        assert_eq!(got[1].0.reason, Reason::OutOfOrder.code());
        assert_eq!(d.counters().holds(), 2);
        let (a, _) = answer(&mut d, &obs(3, 0, 0), 12);
        assert_eq!(a.status, STATUS_OK);
    }

    #[test]
    fn per_camera_images_must_be_one_per_camera() {
        let mut d = daemon(None);
        let mut got = Vec::new();
        let mut publish = |a: &ActionHeader, _: &[f32]| {
            got.push(*a);
            Ok(())
        };
        let px = [0u8; 12];
        let two = [&px[..6], &px[6..]];
        d.handle_observation(
            &obs(1, 0, FLAG_IS_FIRST),
            Images::Cameras(&two),
            0,
            &mut publish,
        );
        d.handle_observation(
            &obs(2, 0, FLAG_IS_FIRST),
            Images::Cameras(&[&px]),
            0,
            &mut publish,
        );
        assert_eq!(got[0].reason, Reason::PayloadLengthMismatch.code());
        assert_eq!(
            (got[1].status, got[1].reason),
            (STATUS_OK, Reason::Ok.code())
        );
    }

    #[test]
    fn a_failing_publisher_is_counted_not_fatal() {
        let mut d = daemon(None);
        let mut publish = |_: &ActionHeader, _: &[f32]| {
            Err(Error::Ipc {
                what: "publishing",
                reason: "no shared memory".into(),
            })
        };
        d.handle_observation(
            &obs(1, 0, FLAG_IS_FIRST),
            Images::Packed(&[0u8; 12]),
            0,
            &mut publish,
        );
        assert_eq!(d.counters().publish_errors, 1);
        assert!(d.take_error().unwrap().contains("no shared memory"));
    }
}
