//! Episode log: round trip, crash truncation, recover, corrupt input.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use robot_io::Error;
use robot_io::log::{
    EpisodeMeta, EpisodeReader, EpisodeWriter, ImageRef, Outcome, Source, Step, StepFlags,
    StepRecord, WriterOptions, read_episode, recover,
};

/// A small deterministic generator (xorshift), so the data are not a pattern the codec
/// could get right by accident.
struct Gen(u64);
impl Gen {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn f32(&mut self) -> f32 {
        // Arbitrary bit patterns of finite floats, including subnormals and -0.0.
        loop {
            let x = f32::from_bits(self.next() as u32);
            if x.is_finite() {
                return x;
            }
        }
    }
}

fn meta() -> EpisodeMeta {
    EpisodeMeta {
        robot: "yam-bimanual".into(),
        task: "sequence-recall".into(),
        instruction: "reproduce the sequence — 3 targets".into(),
        seed: 42,
        fps: 30.0,
        camera_names: vec!["top".into(), "left_wrist".into(), "right_wrist".into()],
        image_height: 12,
        image_width: 16,
        state_dim: 14,
        action_dim: 14,
        action_horizon: 4,
        continues: None,
    }
}

/// The expected steps of a synthetic episode of `n` steps covering every channel case.
fn synthetic(n: u64, seed: u64) -> Vec<Step> {
    let m = meta();
    let mut g = Gen(seed | 1);
    let img = m.camera_names.len() * (m.image_height * m.image_width * 3) as usize;
    (0..n)
        .map(|t| {
            let context_only = t < 5; // a human-video pre-roll
            Step {
                index: t,
                stamp_ns: 1_000_000_000 + t * 33_333_333 + (t % 3),
                state: (0..m.state_dim).map(|_| g.f32()).collect(),
                images: (0..img).map(|_| g.next() as u8).collect(),
                action_chunk: (!context_only && t % 4 != 1).then(|| {
                    (0..m.action_horizon * m.action_dim)
                        .map(|_| g.f32())
                        .collect()
                }),
                action_applied: (!context_only)
                    .then(|| (0..m.action_dim).map(|_| g.f32()).collect()),
                flags: StepFlags {
                    is_first: t == 0 || t == 5,
                    context_only,
                    supervise: !context_only && t % 7 != 0,
                },
                source: if context_only {
                    Source::HumanVideo
                } else {
                    Source::ALL[(t % 3) as usize]
                },
                stage: (t / 10) as i32 - 1,
                latency_ns: (t % 2 == 0).then_some(t * 1000 + 7),
            }
        })
        .collect()
}

fn write_steps<W: std::io::Write + std::io::Seek>(w: &mut EpisodeWriter<W>, steps: &[Step]) {
    let m = w.meta().clone();
    let frame = (m.image_height * m.image_width * 3) as usize;
    for s in steps {
        let images: Vec<ImageRef<'_>> = s
            .images
            .chunks_exact(frame)
            .map(|rgb| ImageRef {
                width: m.image_width,
                height: m.image_height,
                rgb,
            })
            .collect();
        w.write_step(&StepRecord {
            stamp_ns: s.stamp_ns,
            state: &s.state,
            images: &images,
            action_chunk: s.action_chunk.as_deref(),
            action_applied: s.action_applied.as_deref(),
            flags: s.flags,
            source: s.source,
            stage: s.stage,
            latency_ns: s.latency_ns,
        })
        .unwrap();
    }
}

fn small_chunks() -> WriterOptions {
    WriterOptions {
        chunk_size: 4096,
        flush_every_steps: Some(1000),
        compression_level: 0,
    }
}

fn write_file(path: &Path, steps: &[Step], outcome: &Outcome) -> u64 {
    let mut w = EpisodeWriter::create_with_options(path, &meta(), small_chunks()).unwrap();
    write_steps(&mut w, steps);
    w.finish(outcome).unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_same(a: &Step, b: &Step) {
    assert_eq!(a.index, b.index);
    assert_eq!(a.stamp_ns, b.stamp_ns);
    assert_eq!(bits(&a.state), bits(&b.state), "state of step {}", a.index);
    assert_eq!(a.images, b.images, "images of step {}", a.index);
    assert_eq!(
        a.action_chunk.as_deref().map(bits),
        b.action_chunk.as_deref().map(bits)
    );
    assert_eq!(
        a.action_applied.as_deref().map(bits),
        b.action_applied.as_deref().map(bits)
    );
    assert_eq!(
        (a.flags, a.source, a.stage, a.latency_ns),
        (b.flags, b.source, b.stage, b.latency_ns)
    );
}

#[test]
fn round_trip_every_channel_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let steps = synthetic(60, 7);
    let outcome = Outcome {
        success: Some(true),
        stages_completed: 3,
    };
    assert_eq!(write_file(&path, &steps, &outcome), 60);

    let mut r = EpisodeReader::open(&path).unwrap();
    assert_eq!(r.meta(), &meta());
    assert_eq!(r.outcome(), None, "the outcome comes after the last step");
    let mut got = Vec::new();
    while let Some(s) = r.next_step().unwrap() {
        got.push(s);
    }
    assert_eq!(got.len(), steps.len());
    for (a, b) in got.iter().zip(&steps) {
        assert_same(a, b);
    }
    assert_eq!(r.outcome(), Some(&outcome));
    assert_eq!(r.truncation(), None);
    let counts: BTreeMap<String, u64> = r.channel_counts().into_iter().collect();
    assert_eq!(counts["/step"], 60);
    assert_eq!(counts["/camera/right_wrist"], 60);
    assert_eq!(counts["/action/applied"], 55);
    assert_eq!(
        counts["/action/chunk"],
        steps.iter().filter(|s| s.action_chunk.is_some()).count() as u64
    );
    assert_eq!(counts["/policy/latency"], 30);

    // The flat view holds the same values.
    let d = read_episode(&path).unwrap();
    assert_eq!(d.len, 60);
    assert!(!d.truncated());
    assert_eq!(d.outcome, Some(outcome));
    assert_eq!(d.images.len(), 60 * 3 * 12 * 16 * 3);
    assert_eq!(d.action_chunk.len(), 60 * 4 * 14);
    for (t, s) in steps.iter().enumerate() {
        assert_same(&d.step(t).unwrap(), s);
    }
    assert!(d.step(60).is_none());
    assert_eq!(&d.source[..6], &[3, 3, 3, 3, 3, Source::ALL[5 % 3].code()]);
}

#[test]
fn official_summary_reader_sees_every_message() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let steps = synthetic(20, 3);
    write_file(&path, &steps, &Outcome::default());
    let buf = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&buf)
        .unwrap()
        .expect("a finished file has a summary");
    let stats = summary.stats.unwrap();
    let expected: usize = steps
        .iter()
        .map(|s| {
            2 + 3
                + usize::from(s.action_chunk.is_some())
                + usize::from(s.action_applied.is_some())
                + usize::from(s.latency_ns.is_some())
        })
        .sum();
    assert_eq!(stats.message_count as usize, expected);
    assert_eq!(
        summary.metadata_indexes.len(),
        2,
        "opening and closing robottt.episode records"
    );
    let schemas: Vec<&str> = summary.schemas.values().map(|s| s.name.as_str()).collect();
    assert!(schemas.contains(&"foxglove.RawImage"));
    assert_eq!(mcap::MessageStream::new(&buf).unwrap().count(), expected);
}

/// The number of `/step` messages in chunks that end at or before `cut`: what a reader
/// of the cut file can see.
fn steps_in_complete_chunks(buf: &[u8], cut: usize) -> u64 {
    let summary = mcap::Summary::read(buf).unwrap().unwrap();
    let mut n = 0;
    for ci in &summary.chunk_indexes {
        if (ci.chunk_start_offset + ci.chunk_length) as usize <= cut {
            for m in summary.stream_chunk(buf, ci).unwrap() {
                if m.unwrap().channel.topic == "/step" {
                    n += 1;
                }
            }
        }
    }
    n
}

#[test]
fn cut_files_yield_every_complete_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let steps = synthetic(40, 11);
    write_file(
        &path,
        &steps,
        &Outcome {
            success: Some(false),
            stages_completed: 1,
        },
    );
    let buf = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    assert!(
        summary.chunk_indexes.len() > 10,
        "small chunks: {}",
        summary.chunk_indexes.len()
    );
    let data_end = summary
        .chunk_indexes
        .iter()
        .map(|c| c.chunk_start_offset + c.chunk_length)
        .max()
        .unwrap() as usize;

    let mut cuts: Vec<usize> = (0..buf.len()).step_by(211).collect();
    cuts.extend(0..300);
    for ci in &summary.chunk_indexes {
        let end = (ci.chunk_start_offset + ci.chunk_length) as usize;
        cuts.extend([end - 1, end, end + 1]);
    }
    cuts.push(buf.len() - 1);
    cuts.sort_unstable();
    cuts.dedup();
    let mut opened = 0;
    let mut last_steps = 0;
    for &cut in &cuts {
        let reader = EpisodeReader::new(Cursor::new(&buf[..cut]));
        let reader = match reader {
            Ok(r) => r,
            Err(Error::NotAnEpisodeLog(msg)) => {
                assert!(cut < 300, "cut at {cut} of {} refused: {msg}", buf.len());
                continue;
            }
            Err(e) => panic!("cut at {cut}: unexpected error {e}"),
        };
        opened += 1;
        let d = reader
            .read_all()
            .unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        let t = d
            .truncation
            .as_ref()
            .unwrap_or_else(|| panic!("cut at {cut} not reported"));
        assert_eq!(t.steps_read as usize, d.len);
        let expected = if cut >= data_end {
            40
        } else {
            steps_in_complete_chunks(&buf, cut)
        };
        assert_eq!(d.len as u64, expected, "cut at {cut}: {t}");
        assert!(d.len >= last_steps, "monotone in the cut offset");
        last_steps = d.len;
        for (t, s) in steps.iter().take(d.len).enumerate() {
            assert_same(&d.step(t).unwrap(), s);
        }
    }
    assert!(opened > 50);
    // Half-way through the file, most steps are back.
    let half = buf.len() / 2;
    let d = EpisodeReader::new(Cursor::new(&buf[..half]))
        .unwrap()
        .read_all()
        .unwrap();
    assert!(d.len >= 15 && d.len < 40, "cut at half: {} steps", d.len);
}

#[test]
fn recover_rewrites_a_cut_file_whole() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let steps = synthetic(40, 5);
    write_file(
        &path,
        &steps,
        &Outcome {
            success: Some(true),
            stages_completed: 2,
        },
    );
    let buf = std::fs::read(&path).unwrap();
    let cut_path = dir.path().join("cut.mcap");
    let cut = buf.len() * 2 / 3;
    std::fs::write(&cut_path, &buf[..cut]).unwrap();
    assert!(
        mcap::Summary::read(&buf[..cut]).is_err(),
        "the official summary reader fails on it"
    );

    let out = dir.path().join("fixed.mcap");
    let rep = recover(&cut_path, &out).unwrap();
    assert_eq!(rep.steps, steps_in_complete_chunks(&buf, cut));
    assert!(
        rep.problem.as_deref().unwrap().contains("truncated"),
        "{rep:?}"
    );
    assert!(!rep.had_outcome);

    let fixed = std::fs::read(&out).unwrap();
    assert!(mcap::Summary::read(&fixed).unwrap().is_some());
    assert!(mcap::MessageStream::new(&fixed).unwrap().all(|m| m.is_ok()));
    let d = read_episode(&out).unwrap();
    assert!(!d.truncated());
    assert_eq!(d.len as u64, rep.steps);
    assert_eq!(
        d.outcome,
        Some(Outcome {
            success: None,
            stages_completed: 0
        })
    );
    for (t, s) in steps.iter().take(d.len).enumerate() {
        assert_same(&d.step(t).unwrap(), s);
    }
    // A whole file recovers to itself, outcome included.
    let again = dir.path().join("again.mcap");
    let rep = recover(&path, &again).unwrap();
    assert_eq!((rep.steps, rep.problem, rep.had_outcome), (40, None, true));
    assert_eq!(
        read_episode(&again).unwrap().outcome,
        Some(Outcome {
            success: Some(true),
            stages_completed: 2
        })
    );
    assert!(matches!(recover(&path, &path), Err(Error::InvalidInput(_))));
}

#[test]
fn corrupt_headers_and_bodies_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let steps = synthetic(30, 9);
    write_file(&path, &steps, &Outcome::default());
    let buf = std::fs::read(&path).unwrap();
    let open = |b: &[u8]| EpisodeReader::new(Cursor::new(b.to_vec()));

    assert!(
        matches!(open(b"not an mcap file at all"), Err(Error::NotAnEpisodeLog(m)) if m.contains("magic"))
    );
    assert!(matches!(open(&[]), Err(Error::NotAnEpisodeLog(_))));
    // Magic intact, header record damaged: its length field claims 2^60 bytes.
    let mut bad = buf.clone();
    bad[9..17].copy_from_slice(&(1u64 << 60).to_le_bytes());
    assert!(matches!(open(&bad), Err(Error::NotAnEpisodeLog(_))));

    // A byte flipped inside a chunk: the CRC check catches it after the chunks before.
    let summary = mcap::Summary::read(&buf).unwrap().unwrap();
    let ci = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
    let steps_before = steps_in_complete_chunks(&buf, ci.chunk_start_offset as usize);
    let mut bad = buf.clone();
    let at = (ci.chunk_start_offset + ci.chunk_length - 10) as usize;
    bad[at] ^= 0x40;
    let mut r = open(&bad).unwrap();
    let mut n = 0;
    let err = loop {
        match r.next_step() {
            Ok(Some(_)) => n += 1,
            Ok(None) => panic!("corruption not detected"),
            Err(e) => break e,
        }
    };
    assert_eq!(n, steps_before);
    assert!(
        matches!(err, Error::Corrupt { steps_read, .. } if steps_read == steps_before),
        "{err}"
    );
    assert!(
        r.next_step().unwrap().is_none(),
        "the stream ends after an error"
    );
    // recover keeps the steps before the damage.
    let bad_path = dir.path().join("bad.mcap");
    std::fs::write(&bad_path, &bad).unwrap();
    let rep = recover(&bad_path, dir.path().join("bad_fixed.mcap")).unwrap();
    assert_eq!(rep.steps, steps_before);
    assert!(rep.problem.unwrap().contains("corrupt"));
}

/// Writes a raw MCAP with a hand-made `robottt.episode` record (a crafted file).
fn crafted(edit: impl FnOnce(&mut BTreeMap<String, String>)) -> Vec<u8> {
    let mut map = BTreeMap::new();
    for (k, v) in [
        ("format_version", "1"),
        ("robot", "r"),
        ("task", "t"),
        ("instruction", "i"),
        ("seed", "1"),
        ("fps", "30"),
        ("camera_names", "[\"top\"]"),
        ("image_height", "4"),
        ("image_width", "4"),
        ("state_dim", "2"),
        ("action_dim", "2"),
        ("action_horizon", "0"),
        ("complete", "false"),
    ] {
        map.insert(k.to_owned(), v.to_owned());
    }
    edit(&mut map);
    let mut out = Cursor::new(Vec::new());
    {
        let mut w = mcap::Writer::new(&mut out).unwrap();
        w.write_metadata(&mcap::records::Metadata {
            name: "robottt.episode".into(),
            metadata: map,
        })
        .unwrap();
        w.finish().unwrap();
    }
    out.into_inner()
}

#[test]
fn crafted_metadata_is_bounded() {
    let open = |b: Vec<u8>| EpisodeReader::new(Cursor::new(b)).map(|_| ());
    assert!(open(crafted(|_| {})).is_ok());
    assert!(matches!(
        open(crafted(|m| {
            m.insert("state_dim".into(), "1000000000".into());
        })),
        Err(Error::Limit {
            what: "state_dim",
            ..
        })
    ));
    assert!(matches!(
        open(crafted(|m| {
            m.insert("image_width".into(), "100000".into());
        })),
        Err(Error::Limit {
            what: "image width",
            ..
        })
    ));
    let many: Vec<String> = (0..100).map(|i| format!("c{i}")).collect();
    assert!(matches!(
        open(crafted(|m| {
            m.insert("camera_names".into(), serde_json::to_string(&many).unwrap());
        })),
        Err(Error::Limit {
            what: "camera count",
            ..
        })
    ));
    assert!(matches!(
        open(crafted(|m| {
            m.insert("format_version".into(), "9".into());
        })),
        Err(Error::UnsupportedVersion {
            found: 9,
            supported: 1
        })
    ));
    assert!(matches!(
        open(crafted(|m| { m.remove("seed"); })),
        Err(Error::Metadata(s)) if s.contains("seed")
    ));
    // An MCAP without the record is not an episode log.
    let mut out = Cursor::new(Vec::new());
    {
        let mut w = mcap::Writer::new(&mut out).unwrap();
        w.finish().unwrap();
    }
    assert!(matches!(
        open(out.into_inner()),
        Err(Error::NotAnEpisodeLog(_))
    ));
}

#[test]
fn writer_rejects_bad_steps_without_writing() {
    let mut sink = Cursor::new(Vec::new());
    let mut w = EpisodeWriter::new(&mut sink, &meta(), WriterOptions::default()).unwrap();
    let good = synthetic(3, 1);
    write_steps(&mut w, &good[..1]);
    let rgb = vec![0u8; 12 * 16 * 3];
    let imgs = [ImageRef {
        width: 16,
        height: 12,
        rgb: &rgb,
    }; 3];
    let state = [0.0f32; 14];
    let base = StepRecord {
        stamp_ns: 2_000_000_000,
        state: &state,
        images: &imgs,
        action_chunk: None,
        action_applied: None,
        flags: StepFlags::default(),
        source: Source::Policy,
        stage: 0,
        latency_ns: None,
    };
    let short = [0.0f32; 13];
    let small = [ImageRef {
        width: 8,
        height: 12,
        rgb: &rgb[..8 * 12 * 3],
    }; 3];
    let chunk = [0.0f32; 14 * 3];
    for (what, bad) in [
        (
            "state",
            StepRecord {
                state: &short,
                ..base
            },
        ),
        (
            "images",
            StepRecord {
                images: &imgs[..2],
                ..base
            },
        ),
        (
            "is 8x12",
            StepRecord {
                images: &small,
                ..base
            },
        ),
        (
            "chunk",
            StepRecord {
                action_chunk: Some(&chunk),
                ..base
            },
        ),
        (
            "applied",
            StepRecord {
                action_applied: Some(&short),
                ..base
            },
        ),
        (
            "before",
            StepRecord {
                stamp_ns: 5,
                ..base
            },
        ),
    ] {
        match w.write_step(&bad) {
            Err(Error::InvalidInput(msg)) => {
                assert!(msg.contains(what), "{msg} should mention {what}")
            }
            other => panic!("{what}: {other:?}"),
        }
    }
    w.write_step(&base).unwrap();
    assert_eq!(w.finish(&Outcome::default()).unwrap(), 2);
    assert!(matches!(w.write_step(&base), Err(Error::WriterClosed)));
    assert!(matches!(
        w.finish(&Outcome::default()),
        Err(Error::WriterClosed)
    ));
    drop(w);
    let d = EpisodeReader::new(Cursor::new(sink.into_inner()))
        .unwrap()
        .read_all()
        .unwrap();
    assert_eq!(d.len, 2);
    assert_eq!(d.source[1], Source::Policy.code());
}

#[test]
fn unfinished_writer_leaves_a_readable_file_without_outcome() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    {
        let mut w = EpisodeWriter::create(&path, &meta()).unwrap();
        write_steps(&mut w, &synthetic(10, 2));
    }
    let d = read_episode(&path).unwrap();
    assert_eq!((d.len, d.outcome, d.truncated()), (10, None, false));
}

/// Default options bound the loss of a crash: at 30 Hz with three 64×64 cameras, the
/// file on disk never lags the writer by more than ~1 s of steps.
#[test]
fn default_options_flush_at_least_once_a_second() {
    let m = EpisodeMeta {
        image_height: 64,
        image_width: 64,
        ..meta()
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let mut w = EpisodeWriter::create(&path, &m).unwrap();
    let mut g = Gen(99);
    // Noise images (incompressible) and constant images both.
    for t in 0..95u64 {
        let rgb: Vec<u8> = (0..64 * 64 * 3)
            .map(|_| if t % 2 == 0 { g.next() as u8 } else { 7 })
            .collect();
        let imgs = [ImageRef {
            width: 64,
            height: 64,
            rgb: &rgb,
        }; 3];
        let state = [0.5f32; 14];
        w.write_step(&StepRecord {
            stamp_ns: t * 33_333_333,
            state: &state,
            images: &imgs,
            action_chunk: None,
            action_applied: Some(&state),
            flags: StepFlags::default(),
            source: Source::Expert,
            stage: 0,
            latency_ns: None,
        })
        .unwrap();
        // What a kill -9 right now would leave on disk.
        let on_disk = std::fs::read(&path).unwrap();
        let d = EpisodeReader::new(Cursor::new(on_disk))
            .unwrap()
            .read_all()
            .unwrap();
        assert!(
            t + 1 - d.len as u64 <= 30,
            "step {t}: only {} steps on disk",
            d.len
        );
    }
    drop(w);
}

/// A real `kill -9`: a writer process is killed mid-episode; the file it leaves reads
/// back as a clean truncation, and `recover` makes it whole.
#[test]
fn a_killed_writer_process_leaves_a_readable_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("live.mcap");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_robottt-log"))
        .args([
            "synth",
            path.to_str().unwrap(),
            "--steps",
            "100000",
            "--delay-ms",
            "2",
        ])
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait until the writer has flushed a few seconds of episode time.
    let t0 = std::time::Instant::now();
    while std::fs::metadata(&path).map_or(0, |m| m.len()) < 600_000 {
        assert!(
            t0.elapsed() < std::time::Duration::from_secs(60),
            "writer too slow"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let d = read_episode(&path).unwrap();
    let t = d
        .truncation
        .clone()
        .expect("a killed writer leaves no summary");
    assert!(d.len >= 10, "only {} steps survived", d.len);
    assert_eq!(t.steps_read as usize, d.len);
    assert!(d.outcome.is_none());
    for (i, s) in d.stamp_ns.iter().enumerate() {
        assert_eq!(*s, i as u64 * 1_000_000_000 / 30);
    }
    let fixed = dir.path().join("fixed.mcap");
    let rep = recover(&path, &fixed).unwrap();
    assert_eq!(rep.steps as usize, d.len);
    let back = read_episode(&fixed).unwrap();
    assert!(!back.truncated());
    assert_eq!(back.state, d.state);
    assert!(
        mcap::Summary::read(&std::fs::read(&fixed).unwrap())
            .unwrap()
            .is_some()
    );
}

/// Damage anywhere (a flipped byte at 400 places, closed and unclosed files alike) gives
/// steps, a truncation or an error — never a panic, never a wrong value.
#[test]
fn flipped_bytes_never_panic_or_yield_wrong_values() {
    let mut buf = Cursor::new(Vec::new());
    let steps = synthetic(12, 21);
    {
        let mut w = EpisodeWriter::new(&mut buf, &meta(), small_chunks()).unwrap();
        write_steps(&mut w, &steps);
        w.finish(&Outcome::default()).unwrap();
    }
    let buf = buf.into_inner();
    let mut g = Gen(5);
    for _ in 0..400 {
        let mut bad = buf.clone();
        let at = (g.next() % bad.len() as u64) as usize;
        bad[at] ^= 1 << (g.next() % 8);
        for len in [bad.len(), bad.len() - 100] {
            let Ok(mut r) = EpisodeReader::new(Cursor::new(&bad[..len])) else {
                continue;
            };
            let mut t = 0;
            while let Ok(Some(s)) = r.next_step() {
                // Whatever is returned passed its chunk CRC: it is the original.
                assert_same(&s, &steps[t]);
                t += 1;
            }
        }
    }
}

/// The official Python `mcap` package reads a whole file and a recovered one through the
/// summary (`make_reader`), and a cut one up to its last complete chunk
/// (`NonSeekingReader`). Needs the project's venv: `make setup`, then
/// `cargo test -p robot-io --test episode_log -- --ignored`.
#[test]
#[ignore = "needs .venv/bin/python with the mcap package"]
fn official_python_reader_reads_whole_cut_and_recovered_files() {
    let python = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.venv/bin/python");
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole.mcap");
    let steps = synthetic(40, 13);
    write_file(
        &whole,
        &steps,
        &Outcome {
            success: Some(true),
            stages_completed: 1,
        },
    );
    let buf = std::fs::read(&whole).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &buf[..buf.len() / 2]).unwrap();
    let fixed = dir.path().join("fixed.mcap");
    let rep = recover(&cut, &fixed).unwrap();
    let per_step: Vec<usize> = steps
        .iter()
        .map(|s| {
            5 + usize::from(s.action_chunk.is_some())
                + usize::from(s.action_applied.is_some())
                + usize::from(s.latency_ns.is_some())
        })
        .collect();
    let whole_n: usize = per_step.iter().sum();
    let fixed_n: usize = per_step[..rep.steps as usize].iter().sum();
    let script = r#"
import sys
from mcap.reader import make_reader, NonSeekingReader
whole, cut, fixed = sys.argv[1:4]
def count(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        names = [m.name for m in r.iter_metadata()]
        return sum(1 for _ in r.iter_messages()), names
n, names = count(whole)
m, _ = count(fixed)
k = 0
with open(cut, "rb") as f:
    try:
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            k += 1
    except Exception:
        pass
print(n, m, k, ",".join(names))
"#;
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .args([&whole, &cut, &fixed])
        .output()
        .expect("run the venv's python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let fields: Vec<&str> = text.split_whitespace().collect();
    assert_eq!(fields[0].parse::<usize>().unwrap(), whole_n);
    assert_eq!(fields[1].parse::<usize>().unwrap(), fixed_n);
    assert!(
        fields[2].parse::<usize>().unwrap() >= fixed_n,
        "the cut file yields its complete chunks"
    );
    assert_eq!(fields[3], "robottt.episode,robottt.episode");
}

/// `buf`'s records written again by the mcap crate, each message header passed through
/// `edit` first (a crafted file the episode writer would refuse to write).
fn rewritten(buf: &[u8], mut edit: impl FnMut(&mut mcap::records::MessageHeader)) -> Vec<u8> {
    use mcap::records::Record;
    use mcap::sans_io::{LinearReadEvent, LinearReader};
    let mut out = Cursor::new(Vec::new());
    let mut w = mcap::Writer::new(&mut out).unwrap();
    let (mut schemas, mut channels) = (BTreeMap::new(), BTreeMap::new());
    let (mut r, mut src) = (LinearReader::new(), buf);
    while let Some(ev) = r.next_event() {
        match ev.unwrap() {
            LinearReadEvent::ReadRequest(n) => {
                let k = n.min(src.len());
                r.insert(k).copy_from_slice(&src[..k]);
                r.notify_read(k);
                src = &src[k..];
            }
            LinearReadEvent::Record { opcode, data } => {
                match mcap::parse_record(opcode, data).unwrap() {
                    Record::Metadata(m) => w.write_metadata(&m).unwrap(),
                    Record::Schema { header, data } => {
                        let id = w.add_schema(&header.name, &header.encoding, &data).unwrap();
                        schemas.insert(header.id, id);
                    }
                    Record::Channel(c) => {
                        let s = schemas[&c.schema_id];
                        let id = w
                            .add_channel(s, &c.topic, &c.message_encoding, &c.metadata)
                            .unwrap();
                        channels.insert(c.id, id);
                    }
                    Record::Message { mut header, data } => {
                        header.channel_id = channels[&header.channel_id];
                        edit(&mut header);
                        w.write_to_known_channel(&header, &data).unwrap();
                    }
                    _ => {}
                }
            }
        }
    }
    w.finish().unwrap();
    drop(w);
    out.into_inner()
}

/// Fuzzing regression (docs/reliability.md, "Fuzzing"): a step whose time is before the
/// previous step's is damage. The reader used to return it, and `recover` then failed
/// half-way, its writer refusing the step, instead of keeping the steps before it.
#[test]
fn a_step_back_in_time_is_corrupt_and_recover_keeps_the_steps_before() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let steps = synthetic(8, 3);
    write_file(&path, &steps, &Outcome::default());
    let bad = rewritten(&std::fs::read(&path).unwrap(), |h| {
        if h.sequence == 6 {
            h.log_time = 0;
            h.publish_time = 0;
        }
    });
    let mut r = EpisodeReader::new(Cursor::new(&bad)).unwrap();
    let mut n = 0;
    let err = loop {
        match r.next_step() {
            Ok(Some(_)) => n += 1,
            Ok(None) => panic!("a step back in time was read"),
            Err(e) => break e,
        }
    };
    assert_eq!(n, 6);
    assert!(
        matches!(&err, Error::Corrupt { steps_read: 6, reason } if reason.contains("before the previous step")),
        "{err}"
    );
    let bad_path = dir.path().join("bad.mcap");
    std::fs::write(&bad_path, &bad).unwrap();
    let fixed = dir.path().join("fixed.mcap");
    let rep = recover(&bad_path, &fixed).unwrap();
    assert_eq!(rep.steps, 6);
    assert!(rep.problem.unwrap().contains("before the previous step"));
    let d = read_episode(&fixed).unwrap();
    assert_eq!((d.len, d.truncated()), (6, false));
}
