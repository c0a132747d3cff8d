//! The episode log on its own thread (docs/design.md §6): the serving loop hands each step to a
//! bounded queue (`sync_channel`) with `try_send` and never waits on it. When the queue
//! is full, or the disk fails, log records are dropped and counted — actions never are.
//!
//! One MCAP file per episode: a step whose episode number differs from the open file's
//! finishes that file (outcome unknown) and starts `<dir>/<run>-ep<NNNNN>.mcap`.
//! Image buffers go back to the serving loop through a second channel, so a steady
//! stream of steps allocates nothing.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use crate::error::{Error, Result};
use robot_io::log::{
    Continuation, EpisodeMeta, EpisodeWriter, ImageRef, Outcome, Source, StepFlags, StepRecord,
};

/// One step, owned, on its way to the writer.
#[derive(Debug, Clone, Default)]
pub struct StepLog {
    /// Episode number (a new number starts a new file).
    pub episode: u64,
    /// Step time, ns (the daemon's receive time on CLOCK_MONOTONIC).
    pub stamp_ns: u64,
    /// q_t (zeros on a context-only step).
    pub state: Vec<f32>,
    /// All cameras, `n_cams × h × w × 3`.
    pub images: Vec<u8>,
    /// The policy's chunk (before the guard), `H × A`.
    pub chunk: Option<Vec<f32>>,
    /// The applied action (the guarded chunk's first row), `A`.
    pub applied: Option<Vec<f32>>,
    /// Episode start.
    pub is_first: bool,
    /// Context-only step.
    pub context_only: bool,
    /// Observation received → action published, ns.
    pub latency_ns: Option<u64>,
    /// The episode's noise seed (its reset's, else `--seed`), written to the metadata of
    /// the file this step opens; `None`: the run's (`LogTarget::meta.seed`).
    pub seed: Option<u64>,
    /// The episode's instruction (an openpi client's prompt), written to the metadata of
    /// the file this step opens; `None`: the episode's from its first step, else the run's
    /// (the daemon sends it with an episode's first logged step only).
    pub instruction: Option<String>,
}

enum Msg {
    Step(Box<StepLog>),
    EndEpisode(u64),
    /// The first file of this episode continues an earlier one (crash-resume).
    Continues(u64, Continuation),
    Shutdown,
}

/// Counters shared with the log thread.
#[derive(Debug, Default)]
pub struct LogCounters {
    /// Steps written.
    pub written: AtomicU64,
    /// Step records dropped (queue full, disk error, closed writer).
    pub dropped: AtomicU64,
    /// Episode files finished.
    pub files_finished: AtomicU64,
    /// Files started again after a failed write (`-partN`, a full disk).
    pub reopened: AtomicU64,
    /// The latest error, taken by whoever reports it.
    pub last_error: Mutex<Option<String>>,
}

impl LogCounters {
    fn error(&self, msg: String) {
        if let Ok(mut e) = self.last_error.lock() {
            *e = Some(msg);
        }
    }

    /// Takes the latest error (reported once).
    pub fn take_error(&self) -> Option<String> {
        self.last_error.lock().ok().and_then(|mut e| e.take())
    }
}

/// The serving loop's side of the logger.
pub struct Logger {
    target: LogTarget,
    tx: SyncSender<Msg>,
    recycle: Receiver<Vec<u8>>,
    counters: Arc<LogCounters>,
    thread: Option<JoinHandle<()>>,
}

/// Where and what to log.
#[derive(Debug, Clone)]
pub struct LogTarget {
    /// Folder of the files.
    pub dir: PathBuf,
    /// File name prefix of this run (e.g. `yam-bimanual-1765520000-4242`).
    pub run: String,
    /// The metadata of every episode file.
    pub meta: EpisodeMeta,
    /// Steps per file: an episode longer than this goes on in linked `-partN` files
    /// (the MCAP writer holds its file's index in memory until it finishes the file).
    /// `None`: one file per episode.
    pub part_steps: Option<u64>,
}

impl LogTarget {
    /// The file of episode `episode`.
    pub fn path(&self, episode: u64) -> PathBuf {
        self.dir.join(format!("{}-ep{episode:05}.mcap", self.run))
    }

    /// The `part`-th file of episode `episode` after its first (`part` ≥ 1): after a
    /// failed write, or past `part_steps`.
    pub fn part_path(&self, episode: u64, part: u32) -> PathBuf {
        self.dir
            .join(format!("{}-ep{episode:05}-part{part}.mcap", self.run))
    }
}

impl Logger {
    /// Starts the log thread with a queue of `capacity` records. Creates `target.dir`.
    pub fn start(target: LogTarget, capacity: usize) -> Result<Self> {
        std::fs::create_dir_all(&target.dir)
            .map_err(|e| Error::file("create log dir", &target.dir, e))?;
        let (tx, rx) = sync_channel::<Msg>(capacity.max(1));
        let (recycle_tx, recycle) = sync_channel::<Vec<u8>>(capacity.max(1) + 2);
        let counters = Arc::new(LogCounters::default());
        let c = Arc::clone(&counters);
        let for_thread = target.clone();
        let thread = std::thread::Builder::new()
            .name("robottt-log".into())
            .spawn(move || run(for_thread, rx, recycle_tx, c))
            .map_err(|e| Error::LogThread(format!("cannot start it: {e}")))?;
        Ok(Self {
            target,
            tx,
            recycle,
            counters,
            thread: Some(thread),
        })
    }

    /// Counters shared with the thread.
    pub fn counters(&self) -> &LogCounters {
        &self.counters
    }

    /// A buffer for the next step's images (recycled when one came back).
    pub fn image_buffer(&self) -> Vec<u8> {
        let mut b = self.recycle.try_recv().unwrap_or_default();
        b.clear();
        b
    }

    /// Queues a step; drops it (counted) when the queue is full. Never blocks.
    pub fn log(&self, step: StepLog) {
        match self.tx.try_send(Msg::Step(Box::new(step))) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.counters.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// The file episode `episode` is (or will be) logged to first.
    pub fn episode_path(&self, episode: u64) -> PathBuf {
        self.target.path(episode)
    }

    /// Marks episode `episode`'s file (the next one this run opens) as the continuation
    /// of an earlier file (crash-resume): its metadata says which, and from which step.
    /// Sent before any step, so it blocks on a full queue rather than be lost.
    pub fn continues(&self, episode: u64, from: Continuation) {
        let _ = self.tx.send(Msg::Continues(episode, from));
    }

    /// Asks the thread to finish episode `episode`'s file now (a reset). Not blocking: if
    /// the queue is full the next step of a new episode finishes it anyway.
    pub fn end_episode(&self, episode: u64) {
        let _ = self.tx.try_send(Msg::EndEpisode(episode));
    }

    /// Writes what is queued, finishes the open file (outcome unknown) and joins the
    /// thread.
    pub fn shutdown(mut self) -> Result<()> {
        self.stop()
    }

    fn stop(&mut self) -> Result<()> {
        let _ = self.tx.send(Msg::Shutdown);
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| Error::LogThread("it panicked".into())),
            None => Ok(()),
        }
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

struct Open {
    episode: u64,
    path: PathBuf,
    writer: Option<EpisodeWriter>,
    /// Steps of this episode received so far (written or dropped).
    steps: u64,
    /// Files of this episode started after the first (after a failed write or past
    /// `part_steps`).
    part: u32,
    /// The episode step at which the current file began.
    file_start: u64,
    /// The last file of this episode that was created (the next part links to it).
    last_file: Option<String>,
    /// Without a writer: the step at which to try a new file (once a second of steps).
    retry_at: u64,
    /// The seed and instruction of the step that opened the episode (its later files'
    /// metadata).
    seed: Option<u64>,
    instruction: Option<String>,
}

fn finish(open: &mut Option<Open>, counters: &LogCounters) {
    if let Some(mut o) = open.take() {
        finish_file(&mut o, counters);
    }
}

/// Finishes the open file (outcome unknown), if there is one.
fn finish_file(o: &mut Open, counters: &LogCounters) {
    if let Some(mut w) = o.writer.take() {
        let outcome = Outcome {
            success: None,
            stages_completed: 0,
        };
        match w.finish(&outcome) {
            Ok(_) => {
                counters.files_finished.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => counters.error(format!("finishing {}: {e}", o.path.display())),
        }
    }
}

/// A file that holds `part_steps` steps is finished and the episode goes on in the next
/// part, linked to it as after a failed write: each file's in-memory index stays bounded.
fn rotate(o: &mut Open, target: &LogTarget, counters: &LogCounters) {
    let Some(max) = target.part_steps else {
        return;
    };
    if o.writer.is_none() || o.steps - o.file_start < max {
        return;
    }
    finish_file(o, counters);
    if !next_part(o, target, counters) {
        o.retry_at = o.steps + target.meta.fps.max(1.0) as u64;
    }
}

fn write(w: &mut EpisodeWriter, s: &StepLog, meta: &EpisodeMeta) -> robot_io::Result<()> {
    let (h, wd) = (meta.image_height, meta.image_width);
    let frame = h as usize * wd as usize * 3;
    let images: Vec<ImageRef<'_>> = s
        .images
        .chunks(frame.max(1))
        .map(|rgb| ImageRef {
            width: wd,
            height: h,
            rgb,
        })
        .collect();
    w.write_step(&StepRecord {
        stamp_ns: s.stamp_ns,
        state: &s.state,
        images: &images,
        action_chunk: s.chunk.as_deref(),
        action_applied: s.applied.as_deref(),
        flags: StepFlags {
            is_first: s.is_first,
            context_only: s.context_only,
            supervise: false,
        },
        source: Source::Policy,
        stage: 0,
        latency_ns: s.latency_ns,
    })
}

fn open_file(
    target: &LogTarget,
    step: &StepLog,
    counters: &LogCounters,
    continues: &mut Option<(u64, Continuation)>,
) -> Open {
    let episode = step.episode;
    let path = target.path(episode);
    let link = continues.take_if(|(e, _)| *e == episode).map(|(_, c)| c);
    let (seed, instruction) = (step.seed, step.instruction.clone());
    let writer = create(target, &path, seed, instruction.as_deref(), link, counters);
    Open {
        episode,
        last_file: writer.as_ref().map(|_| file_name(&path)),
        path,
        writer,
        steps: 0,
        part: 0,
        file_start: 0,
        retry_at: 0,
        seed,
        instruction,
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn create(
    target: &LogTarget,
    path: &Path,
    seed: Option<u64>,
    instruction: Option<&str>,
    continues: Option<Continuation>,
    counters: &LogCounters,
) -> Option<EpisodeWriter> {
    let meta = EpisodeMeta {
        continues,
        seed: seed.unwrap_or(target.meta.seed),
        instruction: instruction.map_or_else(|| target.meta.instruction.clone(), str::to_owned),
        ..target.meta.clone()
    };
    match EpisodeWriter::create(path, &meta) {
        Ok(w) => Some(w),
        Err(e) => {
            counters.error(format!("cannot start episode log {}: {e}", path.display()));
            None
        }
    }
}

/// After a failed write (a full disk): the episode goes on in a new file, `-partN`,
/// linked to the last one, tried once a second of steps until it can be created; the
/// failed file keeps what it flushed before (docs/serve.md "Logging").
fn retry(o: &mut Open, target: &LogTarget, counters: &LogCounters) {
    if o.writer.is_some() || o.steps < o.retry_at {
        return;
    }
    if next_part(o, target, counters) {
        counters.reopened.fetch_add(1, Ordering::Relaxed);
    } else {
        o.retry_at = o.steps + target.meta.fps.max(1.0) as u64;
    }
}

/// Opens the episode's next `-partN` file, linked to the last one; false if it cannot.
fn next_part(o: &mut Open, target: &LogTarget, counters: &LogCounters) -> bool {
    let path = target.part_path(o.episode, o.part + 1);
    let link = o.last_file.clone().map(|file| Continuation {
        file,
        from_step: o.steps,
    });
    match create(
        target,
        &path,
        o.seed,
        o.instruction.as_deref(),
        link,
        counters,
    ) {
        Some(w) => {
            o.writer = Some(w);
            o.part += 1;
            o.file_start = o.steps;
            o.last_file = Some(file_name(&path));
            o.path = path;
            true
        }
        None => {
            let _ = std::fs::remove_file(&path);
            false
        }
    }
}

fn run(
    target: LogTarget,
    rx: Receiver<Msg>,
    recycle: SyncSender<Vec<u8>>,
    counters: Arc<LogCounters>,
) {
    let mut open: Option<Open> = None;
    let mut continues = None;
    while let Ok(msg) = rx.recv() {
        match msg {
            Msg::Continues(e, c) => continues = Some((e, c)),
            Msg::Step(step) => {
                if open.as_ref().map(|o| o.episode) != Some(step.episode) {
                    finish(&mut open, &counters);
                    open = Some(open_file(&target, &step, &counters, &mut continues));
                }
                let o = open.as_mut().expect("opened above");
                rotate(o, &target, &counters);
                retry(o, &target, &counters);
                let ok = match o.writer.as_mut() {
                    Some(w) => match write(w, &step, &target.meta) {
                        Ok(()) => true,
                        Err(e) => {
                            counters.error(format!("writing {}: {e}", o.path.display()));
                            // Its buffered chunk is lost; what it flushed stays readable.
                            o.writer = None;
                            o.retry_at = o.steps + 1;
                            false
                        }
                    },
                    None => false,
                };
                o.steps += 1;
                if ok {
                    counters.written.fetch_add(1, Ordering::Relaxed);
                } else {
                    counters.dropped.fetch_add(1, Ordering::Relaxed);
                }
                let StepLog { images, .. } = *step;
                let _ = recycle.try_send(images);
            }
            Msg::EndEpisode(e) => {
                if open.as_ref().is_some_and(|o| o.episode == e) {
                    finish(&mut open, &counters);
                }
            }
            Msg::Shutdown => break,
        }
    }
    finish(&mut open, &counters);
}

/// The file name prefix of a run: `<robot>-<unix seconds>-<pid>`.
pub fn run_name(robot: &str) -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    format!("{robot}-{secs}-{}", std::process::id())
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_io::log::read_episode;
    use std::path::Path;

    /// The log files of a run in `dir`, in episode order (for tests and tools).
    fn files_of_run(dir: &Path, run: &str) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|rd| {
                rd.filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| {
                        p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with(run) && n.ends_with(".mcap"))
                    })
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    }

    fn meta() -> EpisodeMeta {
        EpisodeMeta {
            robot: "test".into(),
            task: "serve".into(),
            instruction: "".into(),
            seed: 0,
            fps: 30.0,
            camera_names: vec!["a".into(), "b".into()],
            image_height: 4,
            image_width: 5,
            state_dim: 3,
            action_dim: 3,
            action_horizon: 2,
            continues: None,
        }
    }

    fn step(episode: u64, t: u64) -> StepLog {
        StepLog {
            episode,
            stamp_ns: t * 1000,
            state: vec![t as f32; 3],
            images: vec![t as u8; 2 * 4 * 5 * 3],
            chunk: Some(vec![0.5; 6]),
            applied: Some(vec![0.25; 3]),
            is_first: t == 0,
            context_only: false,
            latency_ns: Some(77),
            seed: if episode == 1 { Some(9) } else { None },
            instruction: (episode == 1).then(|| "stack".to_string()),
        }
    }

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("robottt-serve-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn one_file_per_episode_all_steps_written() {
        let dir = tmpdir("logger");
        let target = LogTarget {
            dir: dir.clone(),
            run: "run".into(),
            meta: meta(),
            part_steps: None,
        };
        let logger = Logger::start(target.clone(), 1024).unwrap();
        for t in 0..10 {
            logger.log(step(0, t));
        }
        logger.end_episode(0);
        for t in 0..4 {
            logger.log(step(1, t));
        }
        let counters = Arc::clone(&logger.counters);
        logger.shutdown().unwrap();
        assert_eq!(counters.dropped.load(Ordering::Relaxed), 0);
        assert_eq!(counters.written.load(Ordering::Relaxed), 14);
        assert_eq!(counters.files_finished.load(Ordering::Relaxed), 2);
        let files = files_of_run(&dir, "run");
        assert_eq!(files, vec![target.path(0), target.path(1)]);
        let ep0 = read_episode(&files[0]).unwrap();
        assert_eq!(ep0.len, 10);
        assert!(!ep0.truncated());
        let s = ep0.step(3).unwrap();
        assert_eq!(s.state, vec![3.0; 3]);
        assert_eq!(s.images, vec![3u8; 120]);
        assert_eq!(s.latency_ns, Some(77));
        let ep1 = read_episode(&files[1]).unwrap();
        assert_eq!(ep1.len, 4);
        // Each file's metadata has its episode's seed, else the run's.
        assert_eq!((ep0.meta.seed, ep1.meta.seed), (0, 9));
        assert_eq!(
            (&*ep0.meta.instruction, &*ep1.meta.instruction),
            ("", "stack")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_long_episode_goes_on_in_linked_parts_of_part_steps() {
        let dir = tmpdir("parts");
        let target = LogTarget {
            dir: dir.clone(),
            run: "run".into(),
            meta: meta(),
            part_steps: Some(25),
        };
        let logger = Logger::start(target.clone(), 1024).unwrap();
        for t in 0..70 {
            logger.log(step(1, t));
        }
        let counters = Arc::clone(&logger.counters);
        logger.shutdown().unwrap();
        assert_eq!(counters.written.load(Ordering::Relaxed), 70);
        assert_eq!(counters.files_finished.load(Ordering::Relaxed), 3);
        // A planned part is not a failure.
        assert_eq!(counters.reopened.load(Ordering::Relaxed), 0);
        let files = vec![
            target.path(1),
            target.part_path(1, 1),
            target.part_path(1, 2),
        ];
        assert_eq!(files_of_run(&dir, "run"), {
            let mut f = files.clone();
            f.sort();
            f
        });
        let mut next_state = 0.0;
        for (i, (f, len)) in files.iter().zip([25, 25, 20]).enumerate() {
            let ep = read_episode(f).unwrap();
            assert!(!ep.truncated());
            assert_eq!(ep.len, len);
            assert_eq!(ep.step(0).unwrap().state, vec![next_state; 3], "file {i}");
            next_state += len as f32;
            // Every part keeps the episode's seed and instruction, and names the file before.
            assert_eq!((ep.meta.seed, &*ep.meta.instruction), (9, "stack"));
            let link = ep
                .meta
                .continues
                .as_ref()
                .map(|c| (c.file.clone(), c.from_step));
            let want = (i > 0).then(|| (file_name(&files[i - 1]), 25 * i as u64));
            assert_eq!(link, want, "file {i}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_failing_disk_drops_records_and_says_why() {
        let dir = tmpdir("logger-fail");
        let target = LogTarget {
            dir: dir.clone(),
            run: "run".into(),
            meta: meta(),
            part_steps: None,
        };
        let logger = Logger::start(target, 16).unwrap();
        // The folder disappears under the daemon: episode files cannot be created.
        std::fs::remove_dir_all(&dir).unwrap();
        for t in 0..5 {
            logger.log(step(0, t));
        }
        let counters = Arc::clone(&logger.counters);
        logger.shutdown().unwrap();
        assert_eq!(counters.dropped.load(Ordering::Relaxed), 5);
        assert_eq!(counters.written.load(Ordering::Relaxed), 0);
        let err = counters.take_error().unwrap();
        assert!(err.contains("cannot start episode log"), "{err}");
    }

    #[test]
    fn a_full_queue_drops_instead_of_blocking() {
        let dir = tmpdir("logger-full");
        let target = LogTarget {
            dir: dir.clone(),
            run: "run".into(),
            meta: meta(),
            part_steps: None,
        };
        let logger = Logger::start(target, 1).unwrap();
        let t0 = std::time::Instant::now();
        for t in 0..2000 {
            logger.log(step(0, t));
        }
        // 2000 try_sends return at once even though the writer is far behind.
        assert!(t0.elapsed() < std::time::Duration::from_secs(2));
        let counters = Arc::clone(&logger.counters);
        logger.shutdown().unwrap();
        let written = counters.written.load(Ordering::Relaxed);
        let dropped = counters.dropped.load(Ordering::Relaxed);
        assert_eq!(written + dropped, 2000);
        assert!(dropped > 0, "a queue of 1 cannot take 2000 steps at once");
        assert_eq!(read_episode(tmpdir_path(&dir)).unwrap().len as u64, written);
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn tmpdir_path(dir: &Path) -> PathBuf {
        files_of_run(dir, "run").remove(0)
    }
}
