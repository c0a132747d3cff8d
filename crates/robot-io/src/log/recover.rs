//! [`recover`]: rewrite a cut-off (or damaged) episode log as a whole file.

use std::path::Path;

use super::{EpisodeReader, EpisodeWriter, Outcome, WriterOptions};
use crate::error::{Error, Result};

/// What [`recover`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecoverReport {
    /// Steps copied to the output.
    pub steps: u64,
    /// Why the input ended early (a cut or damage), `None` if it was whole.
    pub problem: Option<String>,
    /// Whether the input had its closing metadata record (the outcome).
    pub had_outcome: bool,
}

/// Reads every complete step of `input` and writes them, with the same metadata, to a
/// new, whole log at `output` (summary, indexes, end magic), readable by any MCAP reader.
///
/// Stops at the first cut or damage and keeps what precedes it. The outcome is copied
/// when the input has one, otherwise written as unknown (`success = unknown`,
/// 0 stages). Fails if `input` has no readable metadata, or if `output` is `input`.
pub fn recover(input: impl AsRef<Path>, output: impl AsRef<Path>) -> Result<RecoverReport> {
    let (input, output) = (input.as_ref(), output.as_ref());
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize())
        && a == b
    {
        return Err(Error::InvalidInput(format!(
            "recover would overwrite its input {}",
            input.display()
        )));
    }
    let mut reader = EpisodeReader::open(input)?;
    let meta = reader.meta().clone();
    let mut writer = EpisodeWriter::create_with_options(output, &meta, WriterOptions::default())?;
    let mut problem = None;
    loop {
        match reader.next_step() {
            Ok(Some(step)) => {
                let images: Vec<super::ImageRef<'_>> = step
                    .images
                    .chunks_exact(
                        (meta.image_width as usize * meta.image_height as usize * 3).max(1),
                    )
                    .take(meta.camera_names.len())
                    .map(|rgb| super::ImageRef {
                        width: meta.image_width,
                        height: meta.image_height,
                        rgb,
                    })
                    .collect();
                let written = writer.write_step(&super::StepRecord {
                    stamp_ns: step.stamp_ns,
                    state: &step.state,
                    images: &images,
                    action_chunk: step.action_chunk.as_deref(),
                    action_applied: step.action_applied.as_deref(),
                    flags: step.flags,
                    source: step.source,
                    stage: step.stage,
                    latency_ns: step.latency_ns,
                });
                match written {
                    Ok(()) => {}
                    // A step the writer refuses (and so did not write) is damage too: the
                    // steps before it are kept, as for any other.
                    Err(e @ Error::InvalidInput(_)) => {
                        problem = Some(format!("step {} cannot be copied: {e}", step.index));
                        break;
                    }
                    Err(e) => return Err(e),
                }
            }
            Ok(None) => break,
            Err(e) => {
                problem = Some(e.to_string());
                break;
            }
        }
    }
    if problem.is_none() {
        problem = reader.truncation().map(ToString::to_string);
    }
    let outcome = reader.outcome().copied();
    let steps = writer.finish(&outcome.unwrap_or(Outcome::default()))?;
    Ok(RecoverReport {
        steps,
        problem,
        had_outcome: outcome.is_some(),
    })
}
