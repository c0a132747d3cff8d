//! The campaign: seeds first, then mutated corpus entries, each case under
//! `catch_unwind`, a watchdog and the allocation bounds; a depth histogram per target
//! (docs/reliability.md, "Fuzzing").

use std::collections::{BTreeMap, HashSet};
use std::fs::File;
use std::io::Write;
use std::os::fd::AsRawFd;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::alloc::{self, Bounds};
use crate::error::{Error, Result};
use crate::mutate::{self, Field, Rng};

/// How far one case got, and whether it broke a property.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Depth label, numbered so that labels sort by depth (`"3 metadata refused"`).
    pub depth: &'static str,
    /// The error's text or another detail; with the depth it makes the outcome class that
    /// decides whether the input joins the corpus (digits are folded out).
    pub detail: String,
    /// A broken property of the decoder (e.g. accepted, then the engine failed on it).
    pub violation: Option<String>,
    /// An accepted input worth a look that is not a failure (counted, reported).
    pub note: Option<&'static str>,
}

impl Outcome {
    /// An outcome at `depth`.
    pub fn at(depth: &'static str, detail: impl Into<String>) -> Self {
        Self {
            depth,
            detail: detail.into(),
            violation: None,
            note: None,
        }
    }

    /// The same outcome with a broken property.
    pub fn violated(mut self, what: impl Into<String>) -> Self {
        self.violation = Some(what.into());
        self
    }

    /// The same outcome with a note.
    pub fn noted(mut self, note: &'static str) -> Self {
        self.note = Some(note);
        self
    }
}

/// A decoder under test.
pub trait Target {
    /// Short name (`checkpoint`, `mcap`, ...).
    fn name(&self) -> &'static str;
    /// Valid inputs; every one reaches the deepest label.
    fn seeds(&mut self) -> Result<Vec<Vec<u8>>>;
    /// The field map of an input (best effort: as far as it parses).
    fn fields(&self, input: &[u8]) -> Vec<Field>;
    /// A structure-aware mutation, or `None` to use the generic ones.
    fn mutate_structured(
        &self,
        _input: &[u8],
        _corpus: &[Vec<u8>],
        _rng: &mut Rng,
    ) -> Option<Vec<u8>> {
        None
    }
    /// Repairs applied after a mutation with some probability (e.g. zeroed CRCs so a
    /// mutated chunk is parsed, not refused at its checksum).
    fn fixup(&self, _input: &mut Vec<u8>, _rng: &mut Rng) {}
    /// Runs the decoder on `input`.
    fn run(&mut self, input: &[u8]) -> Outcome;
}

/// What a campaign may spend and where it writes.
#[derive(Debug, Clone)]
pub struct Options {
    /// Campaign seed.
    pub seed: u64,
    /// Most cases.
    pub max_cases: u64,
    /// Most wall time.
    pub max_time: Duration,
    /// Per-case limit: a case over it is a hang (report, abort).
    pub case_limit: Duration,
    /// Allocation bounds of a case.
    pub bounds: Bounds,
    /// Folder of crash reports and the last-resort report.
    pub out_dir: PathBuf,
    /// Largest corpus (seeds included).
    pub max_corpus: usize,
}

impl Options {
    /// `max_cases` / `max_time` with defaults for the rest (5 s per case, default
    /// bounds, reports under the system temp folder).
    pub fn new(seed: u64, max_cases: u64, max_time: Duration) -> Self {
        Self {
            seed,
            max_cases,
            max_time,
            case_limit: Duration::from_secs(5),
            bounds: Bounds::default(),
            out_dir: std::env::temp_dir().join("robottt-fuzz"),
            max_corpus: 512,
        }
    }
}

/// A failing case kept for the report.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    /// Case index.
    pub index: u64,
    /// `panic` or `violation`.
    pub kind: &'static str,
    /// The panic message with its location, or the broken property.
    pub message: String,
    /// The saved input (header line, then its bytes).
    pub file: Option<PathBuf>,
}

/// The result of a campaign.
#[derive(Debug, Clone)]
pub struct Report {
    /// Target name.
    pub target: &'static str,
    /// Campaign seed.
    pub seed: u64,
    /// Cases run.
    pub cases: u64,
    /// Seeds among them.
    pub seeds: usize,
    /// Wall time.
    pub elapsed: Duration,
    /// Cases per depth label.
    pub depth: BTreeMap<&'static str, u64>,
    /// Cases per note.
    pub notes: BTreeMap<&'static str, u64>,
    /// Panics caught.
    pub panics: u64,
    /// Broken properties.
    pub violations: u64,
    /// The first failures (at most 20), with their saved inputs.
    pub failures: Vec<Failure>,
    /// Slowest case.
    pub max_case: Duration,
    /// Largest single allocation and largest live growth of a case, bytes (0 when the
    /// bounded allocator is not installed).
    pub max_alloc: (usize, usize),
    /// Whether the allocation bounds were enforced.
    pub bounds_enforced: bool,
    /// Outcome classes seen, and the corpus size at the end.
    pub classes: usize,
    /// Corpus size at the end.
    pub corpus: usize,
}

impl Report {
    /// True when no case panicked or broke a property (hangs and over-bound allocations
    /// abort the process, so a report is only returned without them).
    pub fn clean(&self) -> bool {
        self.panics == 0 && self.violations == 0
    }

    /// The depth histogram on one line (`label: count; ...`).
    pub fn histogram(&self) -> String {
        self.depth
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect::<Vec<_>>()
            .join("; ")
    }

    /// A Markdown table row: target, cases, time, depth histogram, panics, hangs,
    /// over-bound allocations, largest allocation.
    pub fn table_row(&self) -> String {
        format!(
            "| {} | {} | {:.0} s | {} | {} | 0 | 0 | {:.1} MiB |",
            self.target,
            self.cases,
            self.elapsed.as_secs_f64(),
            self.histogram(),
            self.panics + self.violations,
            self.max_alloc.0 as f64 / alloc::MIB as f64,
        )
    }

    /// A human summary (several lines).
    pub fn summary(&self) -> String {
        let mut s = format!(
            "target {} seed {}: {} cases ({} seeds) in {:.1} s, {:.0} cases/s; panics {}, violations {}, \
             hangs 0, over-bound allocations 0 (bounds {}); slowest case {:.1} ms; largest \
             allocation {:.2} MiB, largest live growth {:.2} MiB; {} outcome classes, corpus {}\n  depth: {}",
            self.target,
            self.seed,
            self.cases,
            self.seeds,
            self.elapsed.as_secs_f64(),
            self.cases as f64 / self.elapsed.as_secs_f64().max(1e-9),
            self.panics,
            self.violations,
            if self.bounds_enforced {
                "enforced"
            } else {
                "NOT enforced"
            },
            self.max_case.as_secs_f64() * 1e3,
            self.max_alloc.0 as f64 / alloc::MIB as f64,
            self.max_alloc.1 as f64 / alloc::MIB as f64,
            self.classes,
            self.corpus,
            self.histogram(),
        );
        if !self.notes.is_empty() {
            let n: Vec<String> = self
                .notes
                .iter()
                .map(|(k, v)| format!("{k}: {v}"))
                .collect();
            s.push_str(&format!("\n  notes: {}", n.join("; ")));
        }
        for f in &self.failures {
            s.push_str(&format!(
                "\n  {} at case {}: {} ({})",
                f.kind,
                f.index,
                f.message,
                f.file
                    .as_ref()
                    .map_or("not saved".into(), |p| p.display().to_string())
            ));
        }
        s
    }
}

/// One campaign at a time per process: the allocator's bounds and the watchdog are global.
static CAMPAIGN: Mutex<()> = Mutex::new(());

/// The last panic's message and location (the quiet hook's record).
static LAST_PANIC: Mutex<String> = Mutex::new(String::new());

/// Start of the case in flight, µs since the campaign began (0: none).
static CASE_START_US: AtomicU64 = AtomicU64::new(0);

/// The message of the last panic caught.
fn last_panic() -> String {
    LAST_PANIC
        .lock()
        .map(|s| s.clone())
        .unwrap_or_else(|_| "panic (message lost)".into())
}

/// Words with a digit in them (numbers, hex CRCs, `0x0c`) folded to `#`, so that an
/// outcome class names a kind of result, not a value.
fn fold(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for word in text.split_inclusive(|c: char| !c.is_ascii_alphanumeric()) {
        let (body, sep) = match word.char_indices().last() {
            Some((i, c)) if !c.is_ascii_alphanumeric() => (&word[..i], &word[i..]),
            _ => (word, ""),
        };
        if body.bytes().any(|b| b.is_ascii_digit()) {
            out.push('#');
        } else {
            out.push_str(body);
        }
        out.push_str(sep);
    }
    out
}

/// An outcome class: the depth and the detail folded, cut to 64 characters.
fn class(o: &Outcome) -> String {
    let detail: String = o.detail.chars().take(64).collect();
    let mut s = format!("{}|{}", o.depth, fold(&detail));
    if let Some(n) = o.note {
        s.push('|');
        s.push_str(n);
    }
    s
}

/// Saves a failing input as `<out>/<target>-<seed>-<index>.case`: one header line, then
/// its bytes (`robottt-fuzz repro` reads it back).
fn save(
    out: &Path,
    target: &str,
    seed: u64,
    index: u64,
    message: &str,
    input: &[u8],
) -> Result<PathBuf> {
    std::fs::create_dir_all(out).map_err(|e| Error::io("create", out, e))?;
    let path = out.join(format!("{target}-{seed}-{index}.case"));
    let mut f = File::create(&path).map_err(|e| Error::io("create", &path, e))?;
    let line = message.replace('\n', " ");
    writeln!(
        f,
        "robottt-fuzz {line} target={target} seed={seed} case={index}"
    )
    .and_then(|()| f.write_all(input))
    .map_err(|e| Error::io("write", &path, e))?;
    Ok(path)
}

/// The input of a saved case file (its bytes after the header line, or the whole file
/// when it has no header).
pub fn load_case(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io("read", path, e))?;
    if bytes.starts_with(b"robottt-fuzz ")
        && let Some(nl) = bytes.iter().position(|b| *b == b'\n')
    {
        return Ok(bytes[nl + 1..].to_vec());
    }
    Ok(bytes)
}

/// A watchdog thread: a case running over `limit` is reported and the process aborts.
fn watchdog(limit: Duration, start: Instant, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(10));
            let began = CASE_START_US.load(Ordering::Relaxed);
            if began == 0 {
                continue;
            }
            let now = start.elapsed().as_micros() as u64;
            if now.saturating_sub(began) > limit.as_micros() as u64 {
                alloc::emergency(b"hang: case over its limit (ms) ", limit.as_millis() as u64);
            }
        }
    })
}

/// Runs one case with the bounds armed and the watchdog watching; `Err` is a panic.
fn run_case(
    t: &mut dyn Target,
    index: u64,
    input: &[u8],
    start: Instant,
) -> (Result<Outcome, String>, Duration) {
    let began = Instant::now();
    CASE_START_US.store(
        (start.elapsed().as_micros() as u64).max(1),
        Ordering::Relaxed,
    );
    alloc::arm(index, input);
    let r = catch_unwind(AssertUnwindSafe(|| t.run(input)));
    alloc::disarm();
    CASE_START_US.store(0, Ordering::Relaxed);
    let took = began.elapsed();
    let r = r.map_err(|_| last_panic());
    (r, took)
}

/// The next input: a seed while seeds remain, else a mutated corpus entry.
fn next_input(t: &dyn Target, corpus: &[Vec<u8>], seeds: usize, i: u64, rng: &mut Rng) -> Vec<u8> {
    if (i as usize) < seeds {
        return corpus[i as usize].clone();
    }
    let parent = &corpus[rng.below(corpus.len())];
    let mut input = if rng.chance(1, 2) {
        t.mutate_structured(parent, corpus, rng)
    } else {
        None
    }
    .unwrap_or_else(|| mutate::generic(parent, &t.fields(parent), corpus, rng));
    if rng.chance(1, 2) {
        t.fixup(&mut input, rng);
    }
    input
}

/// The corpus and what the campaign has seen.
struct State {
    n_seeds: usize,
    corpus: Vec<Vec<u8>>,
    /// Depth label of each corpus entry (seeds: as they ran).
    depths: Vec<&'static str>,
    /// Outcome classes seen.
    seen: HashSet<String>,
    /// Failure messages saved (digits folded).
    saved: HashSet<String>,
}

impl State {
    /// Counts case `i`'s result; a new outcome class adds its input to the corpus (in
    /// place of a random non-seed entry once full); a failure is saved once per message.
    fn account(
        &mut self,
        r: &mut Report,
        o: &Options,
        i: u64,
        input: Vec<u8>,
        res: Result<Outcome, String>,
        rng: &mut Rng,
    ) {
        let failure = match res {
            Ok(out) => {
                *r.depth.entry(out.depth).or_insert(0) += 1;
                if let Some(n) = out.note {
                    *r.notes.entry(n).or_insert(0) += 1;
                }
                let failure = out.violation.clone().map(|v| {
                    r.violations += 1;
                    ("violation", v)
                });
                let new_class = self.seen.insert(class(&out));
                if (i as usize) < self.n_seeds {
                    self.depths[i as usize] = out.depth;
                } else if new_class {
                    if self.corpus.len() < o.max_corpus {
                        self.corpus.push(input.clone());
                        self.depths.push(out.depth);
                    } else {
                        // A full corpus keeps its deeper inputs: a new class replaces a
                        // random entry no deeper than itself (labels sort by depth).
                        let k = self.n_seeds + rng.below(self.corpus.len() - self.n_seeds);
                        if out.depth >= self.depths[k] {
                            self.corpus[k] = input.clone();
                            self.depths[k] = out.depth;
                        }
                    }
                }
                failure
            }
            Err(msg) => {
                r.panics += 1;
                *r.depth.entry("! panic").or_insert(0) += 1;
                Some(("panic", msg))
            }
        };
        let Some((kind, message)) = failure else {
            return;
        };
        if r.failures.len() < 20 && self.saved.insert(fold(&message)) {
            let file = save(&o.out_dir, r.target, o.seed, i, &message, &input).ok();
            r.failures.push(Failure {
                index: i,
                kind,
                message,
                file,
            });
        }
    }
}

/// Runs a campaign on `t` (see the module docs).
pub fn campaign(t: &mut dyn Target, o: &Options) -> Result<Report> {
    let _one = CAMPAIGN.lock().unwrap_or_else(|p| p.into_inner());
    let name = t.name();
    let seeds = t.seeds()?;
    if seeds.is_empty() {
        return Err(Error::seed(name, "no seeds"));
    }
    std::fs::create_dir_all(&o.out_dir).map_err(|e| Error::io("create", &o.out_dir, e))?;
    let last_resort = o.out_dir.join(format!("{name}-{}-abort.case", o.seed));
    let report_file =
        File::create(&last_resort).map_err(|e| Error::io("create", &last_resort, e))?;
    let bounds_enforced = alloc::installed();
    alloc::set_bounds(o.bounds);
    alloc::begin_campaign(name, o.seed, report_file.as_raw_fd());
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        if let Ok(mut s) = LAST_PANIC.lock() {
            *s = info.to_string().replace('\n', " ");
        }
    }));
    let start = Instant::now();
    let stop = Arc::new(AtomicBool::new(false));
    let dog = watchdog(o.case_limit, start, Arc::clone(&stop));

    let mut r = Report {
        target: name,
        seed: o.seed,
        cases: 0,
        seeds: seeds.len(),
        elapsed: Duration::ZERO,
        depth: BTreeMap::new(),
        notes: BTreeMap::new(),
        panics: 0,
        violations: 0,
        failures: Vec::new(),
        max_case: Duration::ZERO,
        max_alloc: (0, 0),
        bounds_enforced,
        classes: 0,
        corpus: 0,
    };
    let mut st = State {
        n_seeds: seeds.len(),
        depths: vec![""; seeds.len()],
        corpus: seeds,
        seen: HashSet::new(),
        saved: HashSet::new(),
    };
    let mut i = 0u64;
    while i < o.max_cases && (!i.is_multiple_of(64) || start.elapsed() < o.max_time) {
        let mut rng = Rng::for_case(o.seed, i);
        // A mutator's own panic is the fuzzer's bug: said plainly, not taken for a case's.
        let input = catch_unwind(AssertUnwindSafe(|| {
            next_input(t, &st.corpus, st.n_seeds, i, &mut rng)
        }))
        .map_err(|_| {
            Error::seed(
                name,
                format!("the mutator panicked at case {i}: {}", last_panic()),
            )
        })?;
        let (res, took) = run_case(t, i, &input, start);
        r.max_case = r.max_case.max(took);
        st.account(&mut r, o, i, input, res, &mut rng);
        i += 1;
    }
    r.cases = i;
    r.elapsed = start.elapsed();
    r.max_alloc = alloc::peaks();
    r.classes = st.seen.len();
    r.corpus = st.corpus.len();
    stop.store(true, Ordering::Relaxed);
    let _ = dog.join();
    alloc::end_campaign();
    std::panic::set_hook(hook);
    drop(report_file);
    // Nothing aborted: the last-resort file is empty.
    let _ = std::fs::remove_file(&last_resort);
    Ok(r)
}

/// Runs `t` on one input (a saved case) under the same panic capture and allocation
/// bounds (an over-bound allocation aborts with its report): the outcome, or the panic.
pub fn replay(t: &mut dyn Target, input: &[u8]) -> Result<Outcome, String> {
    let _one = CAMPAIGN.lock().unwrap_or_else(|p| p.into_inner());
    let _ = t.seeds();
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        if let Ok(mut s) = LAST_PANIC.lock() {
            *s = info.to_string().replace('\n', " ");
        }
    }));
    alloc::set_bounds(Bounds::default());
    alloc::begin_campaign(t.name(), 0, -1);
    alloc::arm(0, input);
    let r = catch_unwind(AssertUnwindSafe(|| t.run(input)));
    alloc::disarm();
    alloc::end_campaign();
    std::panic::set_hook(hook);
    r.map_err(|_| LAST_PANIC.lock().map(|s| s.clone()).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_fold_values_not_kinds() {
        assert_eq!(
            fold("record 0x0c: a field of 12 bytes, CRC 1A2B3C4D (robottt.episode)"),
            "record #: a field of # bytes, CRC # (robottt.episode)"
        );
        assert_eq!(fold("step 3 at 1000 ns"), "step # at # ns");
        assert_eq!(fold(""), "");
    }
}
