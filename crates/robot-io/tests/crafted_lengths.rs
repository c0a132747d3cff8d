//! Fuzzing regressions of the episode-log reader (docs/reliability.md, "Fuzzing"): a
//! length prefix inside a record is checked against the record before the mcap crate
//! allocates from it, and a record's length is buffered only as its bytes arrive. A
//! counting allocator measures the largest single request.
#![allow(clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Cursor;
use std::sync::atomic::{AtomicUsize, Ordering};

use robot_io::Error;
use robot_io::log::{EpisodeMeta, EpisodeReader, EpisodeWriter, Outcome, WriterOptions};

/// The system allocator, recording the largest request.
struct Largest;
static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call to `System` unchanged.
unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        LARGEST.fetch_max(l.size(), Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        LARGEST.fetch_max(n, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Largest = Largest;

fn log() -> Vec<u8> {
    let m = EpisodeMeta {
        robot: "r".into(),
        task: "t".into(),
        instruction: "i".into(),
        seed: 1,
        fps: 30.0,
        camera_names: vec![],
        image_height: 0,
        image_width: 0,
        state_dim: 2,
        action_dim: 2,
        action_horizon: 0,
        continues: None,
    };
    let mut buf = Cursor::new(Vec::new());
    let mut w = EpisodeWriter::new(&mut buf, &m, WriterOptions::default()).unwrap();
    w.finish(&Outcome::default()).unwrap();
    drop(w);
    buf.into_inner()
}

/// The offset of the first record with `opcode` (records: opcode u8, length u64, body).
fn find(buf: &[u8], opcode: u8) -> usize {
    let mut pos = 8;
    while buf[pos] != opcode {
        pos += 9 + u64::from_le_bytes(buf[pos + 1..pos + 9].try_into().unwrap()) as usize;
    }
    pos
}

#[test]
fn a_huge_string_length_in_the_metadata_record_is_not_allocated() {
    let mut bad = log();
    let at = find(&bad, 0x0C) + 9; // the record name's u32 length
    // The key of the map's first entry, and the name: each claims ~4 GiB.
    bad[at..at + 4].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    LARGEST.store(0, Ordering::Relaxed);
    let e = EpisodeReader::new(Cursor::new(&bad)).err().unwrap();
    assert!(
        matches!(&e, Error::NotAnEpisodeLog(m) if m.contains("record 0x0c")),
        "{e}"
    );
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(largest < 16 << 20, "largest allocation {largest} bytes");

    // Inside the map: the name intact, the first key's length enlarged.
    let mut bad = log();
    let rec = find(&bad, 0x0C) + 9;
    let name = u32::from_le_bytes(bad[rec..rec + 4].try_into().unwrap()) as usize;
    let key = rec + 4 + name + 4;
    bad[key..key + 4].copy_from_slice(&0x7FFF_FFFFu32.to_le_bytes());
    LARGEST.store(0, Ordering::Relaxed);
    let e = EpisodeReader::new(Cursor::new(&bad)).err().unwrap();
    assert!(matches!(e, Error::NotAnEpisodeLog(_)), "{e}");
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(largest < 16 << 20, "largest allocation {largest} bytes");
}

#[test]
fn a_record_longer_than_the_file_is_not_buffered_whole() {
    let mut bad = log();
    let at = find(&bad, 0x0C);
    // The metadata record claims 200 MiB (under the 256 MiB record limit); the file ends.
    bad[at + 1..at + 9].copy_from_slice(&(200u64 << 20).to_le_bytes());
    bad.truncate(at + 200);
    LARGEST.store(0, Ordering::Relaxed);
    let e = EpisodeReader::new(Cursor::new(&bad)).err().unwrap();
    assert!(
        matches!(e, Error::NotAnEpisodeLog(ref m) if m.contains("truncated")),
        "{e}"
    );
    let largest = LARGEST.load(Ordering::Relaxed);
    assert!(largest < 16 << 20, "largest allocation {largest} bytes");
}
