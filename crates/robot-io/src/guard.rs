//! [`ActionGuard`]: keeps every commanded action inside the robot's joint position
//! limits and a per-step velocity limit, and reports what it changed.
//!
//! Per dimension i, with `p` the previous *applied* command (not the measured state):
//! `applied = clamp(p + clamp(requested − p, −max_step, max_step), lower, upper)`;
//! without a previous command only the position clamp applies. A non-finite request
//! (NaN, ±inf) is replaced by `p` (a hold), or by the limit-clamped 0 without one.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::robot::{ActionDim, ActionLayout};

/// Velocity limits of the guard, as in a daemon's config file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GuardConfig {
    /// Largest joint speed, rad/s.
    pub max_joint_velocity: f64,
    /// Largest gripper speed, gripper units ([0, 1]) per second.
    pub max_gripper_velocity: f64,
    /// Control period, s (1/30 for 30 Hz).
    pub dt_s: f64,
}

/// Why a dimension was changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ClampReason {
    /// The request was NaN or infinite.
    pub non_finite: bool,
    /// The request was outside the position limits.
    pub position: bool,
    /// The request moved more than `max_step` from the previous command.
    pub velocity: bool,
}

/// One change the guard made.
#[derive(Debug, Clone, PartialEq)]
pub struct Clamp {
    /// Row of the chunk (0 for a single action).
    pub step: usize,
    /// Dimension index.
    pub dim: usize,
    /// Joint or gripper name.
    pub name: String,
    /// What was wrong.
    pub reason: ClampReason,
    /// The value asked for (rad, or gripper units).
    pub requested: f32,
    /// The value applied (rad, or gripper units).
    pub applied: f32,
}

impl Clamp {
    /// `|requested − applied|` (infinite for a non-finite request).
    pub fn amount(&self) -> f64 {
        (f64::from(self.requested) - f64::from(self.applied)).abs()
    }
}

/// What [`ActionGuard`] changed in one call.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GuardReport {
    /// Every changed dimension, in order of (step, dim).
    pub clamps: Vec<Clamp>,
}

impl GuardReport {
    /// Nothing was changed.
    pub fn is_clean(&self) -> bool {
        self.clamps.is_empty()
    }

    /// Largest change made (0 when clean).
    pub fn max_amount(&self) -> f64 {
        self.clamps.iter().map(Clamp::amount).fold(0.0, f64::max)
    }
}

/// Clamps actions to position limits and a per-step velocity limit.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionGuard {
    layout: ActionLayout,
    max_step: Vec<f64>,
}

impl ActionGuard {
    /// A guard with explicit per-dimension step limits (rad/step for joints, gripper
    /// units per step for grippers; `f64::INFINITY` turns the velocity limit off).
    pub fn new(layout: ActionLayout, max_step: Vec<f64>) -> Result<Self> {
        if max_step.len() != layout.len() {
            return Err(Error::InvalidInput(format!(
                "{} step limits for {} action dimensions",
                max_step.len(),
                layout.len()
            )));
        }
        if let Some(i) = max_step.iter().position(|m| m.is_nan() || *m < 0.0) {
            return Err(Error::InvalidInput(format!(
                "step limit of {} is {}, must be >= 0",
                layout.name(i),
                max_step[i]
            )));
        }
        Ok(Self { layout, max_step })
    }

    /// A guard whose step limits are `velocity × dt` (rad/s × s for joints).
    pub fn from_config(layout: ActionLayout, cfg: &GuardConfig) -> Result<Self> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(cfg.dt_s) && ok(cfg.max_joint_velocity) && ok(cfg.max_gripper_velocity)) {
            return Err(Error::InvalidInput(format!(
                "guard config needs positive finite velocities and dt, got {cfg:?}"
            )));
        }
        let max_step = layout
            .dims
            .iter()
            .map(|d| match d {
                ActionDim::Joint(_) => cfg.max_joint_velocity * cfg.dt_s,
                ActionDim::Gripper(_) => cfg.max_gripper_velocity * cfg.dt_s,
            })
            .collect();
        Self::new(layout, max_step)
    }

    /// The action layout (names and position limits).
    pub fn layout(&self) -> &ActionLayout {
        &self.layout
    }

    /// Per-dimension step limits.
    pub fn max_step(&self) -> &[f64] {
        &self.max_step
    }

    fn check_len(&self, what: &str, n: usize) -> Result<()> {
        if n != self.layout.len() {
            return Err(Error::InvalidInput(format!(
                "{what} has {n} values, the action has {} dimensions",
                self.layout.len()
            )));
        }
        Ok(())
    }

    fn clamp_row(
        &self,
        step: usize,
        row: &mut [f32],
        previous: Option<&[f32]>,
        report: &mut GuardReport,
    ) {
        for (i, v) in row.iter_mut().enumerate() {
            let (lo, hi) = (self.layout.lower[i], self.layout.upper[i]);
            let requested = *v;
            let prev = previous
                .and_then(|p| p.get(i))
                .map(|&p| f64::from(p))
                .filter(|p| p.is_finite());
            let mut reason = ClampReason::default();
            let mut x = f64::from(requested);
            if !x.is_finite() {
                reason.non_finite = true;
                x = prev.unwrap_or(0.0);
            }
            if let Some(p) = prev {
                let m = self.max_step[i];
                let d = x - p;
                if d.abs() > m {
                    reason.velocity = true;
                    x = p + m.copysign(d);
                }
            }
            if x < lo || x > hi {
                reason.position = true;
                x = x.clamp(lo, hi);
            }
            let applied = x as f32;
            if reason != ClampReason::default() || applied.to_bits() != requested.to_bits() {
                report.clamps.push(Clamp {
                    step,
                    dim: i,
                    name: self.layout.name(i).to_owned(),
                    reason,
                    requested,
                    applied,
                });
            }
            *v = applied;
        }
    }

    /// Guards one action in place (`layout().len()` values) against the previous applied
    /// command. Errors only on a length mismatch.
    pub fn apply(&self, action: &mut [f32], previous: Option<&[f32]>) -> Result<GuardReport> {
        self.check_len("action", action.len())?;
        if let Some(p) = previous {
            self.check_len("previous action", p.len())?;
        }
        let mut report = GuardReport::default();
        self.clamp_row(0, action, previous, &mut report);
        Ok(report)
    }

    /// Guards an action chunk in place (`horizon × layout().len()` values, row-major):
    /// row 0 against `previous`, each later row against the guarded row before it, so
    /// the whole chunk is executable step by step.
    pub fn apply_chunk(&self, chunk: &mut [f32], previous: Option<&[f32]>) -> Result<GuardReport> {
        let a = self.layout.len();
        if a == 0 || !chunk.len().is_multiple_of(a) {
            return Err(Error::InvalidInput(format!(
                "chunk of {} values is not a whole number of {a}-D actions",
                chunk.len()
            )));
        }
        if let Some(p) = previous {
            self.check_len("previous action", p.len())?;
        }
        let mut report = GuardReport::default();
        let mut prev: Option<Vec<f32>> = previous.map(<[f32]>::to_vec);
        for (step, row) in chunk.chunks_exact_mut(a).enumerate() {
            self.clamp_row(step, row, prev.as_deref(), &mut report);
            prev = Some(row.to_vec());
        }
        Ok(report)
    }
}
