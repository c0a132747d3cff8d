//! A short run of every fuzz target (part of `make test`): a few thousand cases or a
//! few seconds each, with the bounded allocator installed. The long runs are
//! `make fuzz` (docs/reliability.md).
#![allow(clippy::unwrap_used, clippy::print_stdout)] // the helper outside #[test] fns

use std::time::Duration;

use robottt_fuzz::alloc::BoundedAlloc;
use robottt_fuzz::engine::{Options, campaign};
use robottt_fuzz::targets;

#[global_allocator]
static ALLOC: BoundedAlloc = BoundedAlloc;

/// Runs `name` for `cases` cases (at most 4 s) and checks it is clean and that its
/// seeds reached the deepest level.
fn short(name: &str, cases: u64, deepest: &str) {
    let mut opts = Options::new(1, cases, Duration::from_secs(4));
    opts.out_dir = std::env::temp_dir().join(format!("robottt-fuzz-test-{}", std::process::id()));
    let mut t = targets::make(name).unwrap();
    let r = campaign(t.as_mut(), &opts).unwrap();
    let _ = std::fs::remove_dir(&opts.out_dir); // only when no failing case was saved
    println!("{}", r.summary());
    assert!(r.bounds_enforced);
    assert!(r.clean(), "{}", r.summary());
    let deep = r.depth.get(deepest).copied().unwrap_or(0);
    assert!(deep > 0, "no case reached {deepest:?}: {}", r.summary());
    assert!(r.cases > r.seeds as u64, "{}", r.summary());
}

#[test]
fn checkpoint() {
    short("checkpoint", 1500, "6 stepped");
}

#[test]
fn mcap_reader() {
    short("mcap", 4000, "6 whole");
}

#[test]
fn recover() {
    short("recover", 800, "5 recovered whole");
}

#[test]
fn snapshot() {
    short("snapshot", 3000, "7 stepped");
}

#[test]
fn observation() {
    short("observation", 5000, "9 served");
}

#[test]
fn control() {
    short("control", 20_000, "req 4 accepted");
}

#[test]
fn config() {
    short("config", 5000, "3 accepted");
}

#[test]
fn openpi() {
    short("openpi", 6000, "4 acted");
}

#[test]
fn websocket() {
    short("websocket", 6000, "2 closed by the client");
}

#[test]
fn every_target_is_tested() {
    assert_eq!(
        targets::NAMES.len(),
        9,
        "add a short run above for a new target"
    );
}
