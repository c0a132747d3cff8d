//! `config`: the daemon's TOML file, parsed with robottt-serve's own `FileConfig` and
//! merged with an empty command line (`ServeConfig::merge`, docs/serve.md). An accepted
//! config the daemon would trip on (an infinite guard bound, a log queue over its limit)
//! is a violation (docs/reliability.md, "Findings for robottt-serve").

use robottt_serve::config::{Cli, FileConfig, MAX_LOG_QUEUE, ServeConfig};

use crate::engine::{Outcome, Target};
use crate::error::Result;
use crate::mutate::{Field, Kind, Rng};

/// The daemon config target.
#[derive(Debug, Default, Clone, Copy)]
pub struct Config;

const NULL_POLICY: &str = r#"policy = "null"
robot = "yam-bimanual"
log_dir = "/tmp/logs"
urdf = "assets/yam_bimanual.urdf"
max_velocity = 0.1
max_gripper_step = 0.1
stale_ms = 200
stats_every_s = 10.0
seed = 7
instruction = "put the part in the socket"
task = "serve"
fps = 30.0
log_queue = 64
spin_us = 200
null_cameras = 3
null_image_size = 224
null_state_dim = 14
null_horizon = 16
"#;

const CHECKPOINT: &str = "checkpoint = \"runs/demo/model.safetensors\"\nmax_velocity = 0.05\nstale_ms = 0\nrobot = \"r1\"\n";

/// TOML values at the edges of what a key may hold.
fn value(rng: &mut Rng) -> String {
    let v = *rng.pick(&[
        "0",
        "1",
        "-1",
        "9223372036854775807",
        "-9223372036854775808",
        "18446744073709551615",
        "4294967296",
        "1099511627776",
        "nan",
        "inf",
        "-inf",
        "+inf",
        "1e308",
        "1e-308",
        "0.0",
        "-0.0",
        "\"\"",
        "\"null\"",
        "\"checkpoint\"",
        "\"a/b\"",
        "\"\\u0000\"",
        "true",
        "[]",
        "{}",
        "1979-05-27T07:32:00Z",
        "0x7fffffff",
        "'''x'''",
    ]);
    if rng.chance(1, 40) {
        return format!("\"{}\"", "é".repeat(5000));
    }
    v.to_owned()
}

impl Target for Config {
    fn name(&self) -> &'static str {
        "config"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        Ok(vec![
            NULL_POLICY.as_bytes().to_vec(),
            CHECKPOINT.as_bytes().to_vec(),
        ])
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        // Each line is a text field; numbers on it are where digits flip.
        let mut f = Vec::new();
        let mut start = 0;
        for (i, b) in input.iter().enumerate() {
            if *b == b'\n' {
                f.push(Field::new(start, i - start, Kind::Text));
                start = i + 1;
            }
        }
        f
    }

    fn mutate_structured(
        &self,
        input: &[u8],
        corpus: &[Vec<u8>],
        rng: &mut Rng,
    ) -> Option<Vec<u8>> {
        let text = std::str::from_utf8(input).ok()?;
        let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
        if lines.is_empty() {
            lines.push(String::new());
        }
        for _ in 0..1 + rng.below(3) {
            let i = rng.below(lines.len());
            match rng.below(8) {
                0 => {
                    let l = lines[i].clone();
                    lines.insert(i, l);
                }
                1 if lines.len() > 1 => {
                    lines.remove(i);
                }
                2 => lines.insert(i, format!("unknown_key = {}", value(rng))),
                3 => lines.insert(
                    i,
                    (*rng.pick(&["[table]", "[[array]]", "= 1", "a.b = 1"])).to_owned(),
                ),
                4 => {
                    // A line from another input (keys of one seed into the other).
                    let other = std::str::from_utf8(rng.pick(corpus).as_slice()).unwrap_or("");
                    let ls: Vec<&str> = other.lines().collect();
                    if !ls.is_empty() {
                        lines.insert(i, (*rng.pick(&ls)).to_owned());
                    }
                }
                _ => {
                    let key = lines[i].split('=').next().unwrap_or("").trim().to_owned();
                    if !key.is_empty() {
                        lines[i] = format!("{key} = {}", value(rng));
                    }
                }
            }
        }
        let mut out = lines.join("\n");
        out.push('\n');
        Some(out.into_bytes())
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        let Ok(text) = std::str::from_utf8(input) else {
            return Outcome::at("0 not UTF-8", "");
        };
        let file: FileConfig = match toml::from_str(text) {
            Ok(f) => f,
            Err(e) => {
                let first = e.to_string().lines().next().unwrap_or("").to_owned();
                return Outcome::at("1 TOML refused", first);
            }
        };
        match ServeConfig::merge(&Cli::default(), &file) {
            Err(e) => Outcome::at("2 values refused", e.to_string()),
            Ok(c) => {
                let o = Outcome::at("3 accepted", "");
                if !c.max_velocity.is_finite() || !c.max_gripper_step.is_finite() {
                    o.violated("an infinite max_velocity or max_gripper_step was accepted")
                } else if c.log_queue > MAX_LOG_QUEUE {
                    o.violated(format!(
                        "log_queue {} over its limit was accepted",
                        c.log_queue
                    ))
                } else {
                    o
                }
            }
        }
    }
}
