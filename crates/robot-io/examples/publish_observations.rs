//! Publishes synthetic observations on `robottt/<robot>/observation` at 30 Hz, for
//! trying subscribers in other processes (e.g. Python through the `iceoryx2` package):
//! `cargo run -p robot-io --example publish_observations -- <robot> [count]`.
#![allow(clippy::print_stdout)]

use std::time::Duration;

use robot_io::payload::{FLAG_IS_FIRST, ObservationHeader, ObservationSpec};
use robot_io::service::{ObservationSender, ServiceNames, create_node};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let robot = args.next().unwrap_or_else(|| "yam-bimanual".into());
    let count: u64 = args.next().map_or(Ok(90), |s| s.parse())?;
    let spec = ObservationSpec {
        state_dim: 14,
        n_cams: 3,
        height: 8,
        width: 8,
    };
    let node = create_node()?;
    let names = ServiceNames::new(&robot);
    let tx = ObservationSender::open(&node, &names.observation, spec.payload_len())?;
    for seq in 0..count {
        let state: Vec<f32> = (0..14).map(|j| seq as f32 + j as f32 * 0.5).collect();
        let mut h = ObservationHeader::new(seq, seq * 33_333_333, &state, &spec)?;
        h.episode_id = 5;
        if seq == 0 {
            h.flags = FLAG_IS_FIRST;
        }
        let img: Vec<u8> = (0..spec.payload_len())
            .map(|i| ((i as u64 + seq) % 256) as u8)
            .collect();
        tx.send(&h, &img)?;
        std::thread::sleep(Duration::from_millis(33));
    }
    println!("published {count} observations on {}", names.observation);
    Ok(())
}
