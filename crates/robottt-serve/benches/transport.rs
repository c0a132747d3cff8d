//! Transport floor: observation → action round trip through `robottt-serve --policy null`
//! from robot-io's Rust client (`RobotClient`), 3 cameras 224 × 224 rgb8 + 14-D
//! state out, a 16 × 14 chunk back (benches/transport.py measures the Python client and
//! the websocket peer). `cargo bench --bench transport [-- N] [--spin-us 0,200]`.
//!
//! Each `--spin-us` value (default `0,200`) is one run: the daemon started with that
//! `--spin-us`, the client polling for the answer for as long before it sleeps on the
//! event (`RobotClient::with_spin_ns`); 0 is the plain blocking wait.
//! `DAEMON:CLIENT` (e.g. `200:0`) gives the two sides different budgets.
#![allow(clippy::print_stdout, clippy::unwrap_used, clippy::print_stderr)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Instant;

use robot_io::client::RobotClient;
use robot_io::clock::{Clock, SystemMonotonic};
use robot_io::payload::{ObservationHeader, ObservationSpec, STATUS_OK};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut n = 20_000usize;
    let mut spins = parse_list("0,200");
    let mut i = 0;
    while i < args.len() {
        let a = &args[i];
        if let Some(v) = a.strip_prefix("--spin-us=") {
            spins = parse_list(v);
        } else if a == "--spin-us" {
            i += 1;
            spins = parse_list(&args[i]);
        } else if let Ok(v) = a.parse() {
            n = v;
        }
        i += 1;
    }
    for spin_us in spins {
        run(n, spin_us);
    }
}

/// `0,200,200:0`: spin budgets, µs, each `DAEMON[:CLIENT]` (the client's defaults to
/// the daemon's).
fn parse_list(v: &str) -> Vec<(u64, u64)> {
    v.split(',')
        .map(|x| match x.trim().split_once(':') {
            Some((d, c)) => (d.parse().unwrap(), c.parse().unwrap()),
            None => {
                let d = x.trim().parse().unwrap();
                (d, d)
            }
        })
        .collect()
}

fn run(n: usize, (spin_us, client_spin_us): (u64, u64)) {
    let robot = format!("bench-rs-{}-{spin_us}-{client_spin_us}", std::process::id());
    let mut child = Command::new(env!("CARGO_BIN_EXE_robottt-serve"))
        .args([
            "--policy",
            "null",
            "--robot",
            &robot,
            "--stats-every-s",
            "0",
            "--spin-us",
            &spin_us.to_string(),
        ])
        .args(["--max-velocity", "10", "--max-gripper-step", "1"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    for line in lines.by_ref() {
        if line.unwrap().contains("ready") {
            break;
        }
    }
    std::thread::spawn(move || for _ in lines {});

    let spec = ObservationSpec {
        state_dim: 14,
        n_cams: 3,
        height: 224,
        width: 224,
    };
    let mut client = RobotClient::connect(&robot, spec.payload_len())
        .unwrap()
        .with_spin_ns(client_spin_us * 1_000);
    let images: Vec<u8> = (0..spec.payload_len()).map(|i| (i % 251) as u8).collect();
    let state: Vec<f32> = (0..14).map(|i| 0.1 + 0.02 * i as f32).collect();
    let cpu0 = self_cpu_s() + process_cpu_s(child.id());
    let origin = Instant::now();
    let warmup = n / 10;
    let mut rtt = Vec::with_capacity(n);
    for seq in 1..=(n + warmup) as u64 {
        let h = ObservationHeader::new(0, SystemMonotonic.now_ns(), &state, &spec).unwrap();
        let t0 = Instant::now();
        let a = client.send(h, &images).unwrap();
        assert_eq!(a.status(), STATUS_OK);
        assert_eq!(a.chunk.len(), 16 * 14);
        if seq as usize > warmup {
            rtt.push(t0.elapsed().as_nanos() as u64);
        }
    }
    let total = origin.elapsed();
    let cpu_s = self_cpu_s() + process_cpu_s(child.id()) - cpu0;
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
    rtt.sort_unstable();
    let q = |p: f64| rtt[((p * rtt.len() as f64) as usize).min(rtt.len() - 1)] as f64 / 1e3;
    println!(
        "iceoryx2 round trip, Rust client, spin daemon {spin_us} us client {client_spin_us} us, n={}: p50 {:.1} us, p90 {:.1} us, p99 {:.1} us, max {:.1} us ({:.1} s, {:.2} s CPU)",
        rtt.len(),
        q(0.5),
        q(0.9),
        q(0.99),
        q(1.0),
        total.as_secs_f64(),
        cpu_s
    );
}

/// CPU time (user + system) of this process so far, s.
fn self_cpu_s() -> f64 {
    process_cpu_s(std::process::id())
}

/// CPU time (user + system) of process `pid` so far, s (from /proc/<pid>/stat; 0 if
/// unreadable). Counts the spin: what the client and the daemon burnt together.
fn process_cpu_s(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0.0;
    };
    // Fields after the ")" that ends the command name: utime and stime are 14 and 15.
    let rest = &stat[stat.rfind(')').map_or(0, |i| i + 2)..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let t = |k: usize| {
        f.get(k - 3)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (t(14) + t(15)) / ticks
}
