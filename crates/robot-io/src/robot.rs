//! The robot model from a URDF (urdf-rs + nalgebra): joints, limits, kinematic chains
//! and forward kinematics, and the 14-D action layout of the bimanual YAM station.
//!
//! A joint's transform is `T = origin · motion(q)`, where `origin` is the URDF
//! `<origin xyz rpy>` (translation, then rotation `R = Rz(yaw)·Ry(pitch)·Rx(roll)`), and
//! `motion` rotates by `q` rad about the unit axis (revolute, continuous), translates by
//! `q` m along it (prismatic) or is the identity (fixed). A link's pose is the product
//! of the transforms of the joints from the chain's base down to it.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// How a joint moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis within [lower, upper] rad.
    Revolute,
    /// Rotation about the axis without limits.
    Continuous,
    /// Translation along the axis within [lower, upper] m.
    Prismatic,
    /// No motion.
    Fixed,
}

/// One joint of the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Joint name, e.g. `left_joint1`.
    pub name: String,
    /// How it moves.
    pub kind: JointKind,
    /// Parent link name.
    pub parent: String,
    /// Child link name.
    pub child: String,
    /// Child frame in the parent frame at q = 0 (m, rad).
    pub origin: Isometry3<f64>,
    /// Unit motion axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    /// Lower position limit (rad or m); `-inf` for continuous joints.
    pub lower: f64,
    /// Upper position limit (rad or m); `+inf` for continuous joints.
    pub upper: f64,
    /// Velocity limit from the URDF (rad/s or m/s); 0 when the file gives none.
    pub velocity: f64,
}

impl Joint {
    /// Whether the joint moves (has a position).
    pub fn is_actuated(&self) -> bool {
        self.kind != JointKind::Fixed
    }

    /// The joint's transform, parent frame ← child frame, at position `q` (rad or m).
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        let motion = match self.kind {
            JointKind::Revolute | JointKind::Continuous => Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&self.axis, q),
            ),
            JointKind::Prismatic => Isometry3::from_parts(
                Translation3::from(self.axis.into_inner() * q),
                UnitQuaternion::identity(),
            ),
            JointKind::Fixed => Isometry3::identity(),
        };
        self.origin * motion
    }
}

/// The rotation of URDF `rpy` (rad): `R = Rz(yaw) · Ry(pitch) · Rx(roll)`.
pub fn rpy_rotation(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    let x = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), roll);
    let y = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch);
    let z = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    z * y * x
}

/// A robot's kinematic tree.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// The URDF robot name.
    pub name: String,
    joints: Vec<Joint>,
    links: Vec<String>,
    by_name: HashMap<String, usize>,
    by_child: HashMap<String, usize>,
}

impl RobotModel {
    /// Parses a URDF file.
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            action: "read",
            path: path.to_owned(),
            source,
        })?;
        Self::from_urdf_str(&text)
    }

    /// Parses a URDF document.
    pub fn from_urdf_str(urdf: &str) -> Result<Self> {
        let robot = urdf_rs::read_from_string(urdf).map_err(|e| Error::Urdf(e.to_string()))?;
        let links: Vec<String> = robot.links.iter().map(|l| l.name.clone()).collect();
        let mut joints = Vec::with_capacity(robot.joints.len());
        let mut by_name = HashMap::new();
        let mut by_child = HashMap::new();
        for j in &robot.joints {
            let kind = match j.joint_type {
                urdf_rs::JointType::Revolute => JointKind::Revolute,
                urdf_rs::JointType::Continuous => JointKind::Continuous,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                urdf_rs::JointType::Fixed => JointKind::Fixed,
                ref other => {
                    return Err(Error::Model(format!(
                        "joint {:?} has type {other:?}; only revolute, continuous, prismatic and fixed are supported",
                        j.name
                    )));
                }
            };
            let xyz = j.origin.xyz.0;
            let rpy = j.origin.rpy.0;
            let values = xyz.iter().chain(&rpy).chain(j.axis.xyz.0.iter());
            if values.clone().any(|v| !v.is_finite()) {
                return Err(Error::Model(format!(
                    "joint {:?} has a non-finite origin or axis",
                    j.name
                )));
            }
            let axis = Unit::try_new(Vector3::from(j.axis.xyz.0), 1e-9)
                .ok_or_else(|| Error::Model(format!("joint {:?} has a zero axis", j.name)))?;
            let (lower, upper) = match kind {
                JointKind::Continuous => (f64::NEG_INFINITY, f64::INFINITY),
                JointKind::Fixed => (0.0, 0.0),
                _ => (j.limit.lower, j.limit.upper),
            };
            if lower.is_nan() || upper.is_nan() || lower > upper {
                return Err(Error::Model(format!(
                    "joint {:?}: lower limit {lower} is above upper limit {upper}",
                    j.name
                )));
            }
            let joint = Joint {
                name: j.name.clone(),
                kind,
                parent: j.parent.link.clone(),
                child: j.child.link.clone(),
                origin: Isometry3::from_parts(
                    Translation3::new(xyz[0], xyz[1], xyz[2]),
                    rpy_rotation(rpy[0], rpy[1], rpy[2]),
                ),
                axis,
                lower,
                upper,
                velocity: if j.limit.velocity.is_finite() {
                    j.limit.velocity
                } else {
                    0.0
                },
            };
            if by_name.insert(joint.name.clone(), joints.len()).is_some() {
                return Err(Error::Model(format!("two joints named {:?}", joint.name)));
            }
            if by_child.insert(joint.child.clone(), joints.len()).is_some() {
                return Err(Error::Model(format!(
                    "link {:?} is the child of two joints",
                    joint.child
                )));
            }
            joints.push(joint);
        }
        Ok(Self {
            name: robot.name,
            joints,
            links,
            by_name,
            by_child,
        })
    }

    /// All joints, in file order.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// All link names, in file order.
    pub fn links(&self) -> &[String] {
        &self.links
    }

    /// The joint named `name`.
    pub fn joint(&self, name: &str) -> Result<&Joint> {
        self.by_name
            .get(name)
            .map(|&i| &self.joints[i])
            .ok_or_else(|| Error::Model(format!("no joint named {name:?}")))
    }

    /// The joints from `base` (a link) down to `tip` (a link), in order from the base.
    pub fn chain(&self, base: &str, tip: &str) -> Result<Chain> {
        for l in [base, tip] {
            if !self.links.iter().any(|n| n == l) {
                return Err(Error::Model(format!("no link named {l:?}")));
            }
        }
        let mut joints = Vec::new();
        let mut link = tip;
        while link != base {
            let Some(&j) = self.by_child.get(link) else {
                return Err(Error::Model(format!(
                    "link {tip:?} is not below link {base:?}"
                )));
            };
            if joints.len() > self.joints.len() {
                return Err(Error::Model(format!(
                    "the joints above {tip:?} form a loop"
                )));
            }
            joints.push(self.joints[j].clone());
            link = &self.joints[j].parent;
        }
        joints.reverse();
        Ok(Chain {
            base: base.to_owned(),
            tip: tip.to_owned(),
            joints,
        })
    }
}

/// A serial chain of joints from a base link to a tip link.
#[derive(Debug, Clone)]
pub struct Chain {
    /// Base link.
    pub base: String,
    /// Tip link.
    pub tip: String,
    joints: Vec<Joint>,
}

impl Chain {
    /// Every joint of the chain (fixed ones included), from the base.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// The actuated joints, from the base: the order of `q` in [`forward`](Self::forward).
    pub fn actuated(&self) -> impl Iterator<Item = &Joint> {
        self.joints.iter().filter(|j| j.is_actuated())
    }

    /// Number of actuated joints.
    pub fn dof(&self) -> usize {
        self.actuated().count()
    }

    /// Pose of the tip in the base frame (m, rad) at actuated positions `q` (rad or m,
    /// base first, `dof()` values).
    pub fn forward(&self, q: &[f64]) -> Result<Isometry3<f64>> {
        if q.len() != self.dof() {
            return Err(Error::InvalidInput(format!(
                "chain {} → {} has {} actuated joints, got {} positions",
                self.base,
                self.tip,
                self.dof(),
                q.len()
            )));
        }
        let mut t = Isometry3::identity();
        let mut qs = q.iter();
        for j in &self.joints {
            let qj = if j.is_actuated() {
                qs.next().copied().unwrap_or(0.0)
            } else {
                0.0
            };
            t *= j.transform(qj);
        }
        Ok(t)
    }
}

/// Per-finger travel (m) from closed (gripper 0) to open (gripper 1), YAM.
pub const GRIPPER_TRAVEL_M: f64 = 0.041;

/// Gripper command in [0, 1] (1 open) → finger joint position (m): the URDF's finger
/// joints are 0 when open and −0.041 m when closed (`0 − travel · (1 − g)`).
pub fn gripper_to_finger(g: f64) -> f64 {
    -GRIPPER_TRAVEL_M * (1.0 - g.clamp(0.0, 1.0))
}

/// Finger joint position (m) → gripper command in [0, 1] (clamped).
pub fn finger_to_gripper(finger: f64) -> f64 {
    (1.0 + finger / GRIPPER_TRAVEL_M).clamp(0.0, 1.0)
}

/// What one dimension of an action vector drives.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionDim {
    /// A joint position target (rad), limits from the URDF.
    Joint(String),
    /// A gripper command in [0, 1] (1 open).
    Gripper(String),
}

/// The meaning and limits of each dimension of an action (or state) vector.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionLayout {
    /// One entry per dimension.
    pub dims: Vec<ActionDim>,
    /// Lower position limit per dimension (rad; 0 for grippers).
    pub lower: Vec<f64>,
    /// Upper position limit per dimension (rad; 1 for grippers).
    pub upper: Vec<f64>,
}

impl ActionLayout {
    /// The 14-D bimanual YAM layout: `left_joint1..6`, left gripper, `right_joint1..6`,
    /// right gripper, with joint limits read from `model` (prefixes `left_`, `right_`).
    pub fn yam_bimanual(model: &RobotModel) -> Result<Self> {
        let mut dims = Vec::with_capacity(14);
        for side in ["left", "right"] {
            for j in 1..=6 {
                dims.push(ActionDim::Joint(format!("{side}_joint{j}")));
            }
            dims.push(ActionDim::Gripper(format!("{side}_gripper")));
        }
        Self::new(model, dims)
    }

    /// A layout from explicit dimensions; joint limits come from `model`.
    pub fn new(model: &RobotModel, dims: Vec<ActionDim>) -> Result<Self> {
        let mut lower = Vec::with_capacity(dims.len());
        let mut upper = Vec::with_capacity(dims.len());
        for d in &dims {
            match d {
                ActionDim::Joint(name) => {
                    let j = model.joint(name)?;
                    if !j.is_actuated() {
                        return Err(Error::Model(format!("joint {name:?} is fixed")));
                    }
                    lower.push(j.lower);
                    upper.push(j.upper);
                }
                ActionDim::Gripper(_) => {
                    lower.push(0.0);
                    upper.push(1.0);
                }
            }
        }
        Ok(Self { dims, lower, upper })
    }

    /// Number of dimensions.
    pub fn len(&self) -> usize {
        self.dims.len()
    }

    /// Whether the layout is empty.
    pub fn is_empty(&self) -> bool {
        self.dims.is_empty()
    }

    /// The name of dimension `i` (joint or gripper).
    pub fn name(&self, i: usize) -> &str {
        match self.dims.get(i) {
            Some(ActionDim::Joint(n)) | Some(ActionDim::Gripper(n)) => n,
            None => "?",
        }
    }
}
