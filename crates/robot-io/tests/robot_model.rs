//! Robot model and action guard: FK against poses computed by hand from the YAM table,
//! limits from the URDF, and what the guard clamps.
#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns

use std::f64::consts::FRAC_PI_2;

use nalgebra::{Matrix3, Point3, Vector3};
use robot_io::Error;
use robot_io::guard::{ActionGuard, GuardConfig};
use robot_io::robot::{
    ActionLayout, JointKind, RobotModel, finger_to_gripper, gripper_to_finger, rpy_rotation,
};

fn fixture() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/yam_arm.urdf"
    ))
    .expect("fixture parses")
}

fn station() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/yam_bimanual.urdf"
    ))
    .expect("shipped URDF parses")
}

fn close(a: Vector3<f64>, b: Vector3<f64>, tol: f64) -> bool {
    (a - b).norm() < tol
}

/// The table rounds π/2 and π to 4 decimals: positions agree with exact angles to ~1e-5 m.
const TOL: f64 = 1e-4;

#[test]
fn rpy_is_z_then_y_then_x() {
    // rpy (0, π/2, π) = Rz(π)·Ry(π/2), by hand.
    let r = rpy_rotation(0.0, FRAC_PI_2, std::f64::consts::PI).to_rotation_matrix();
    let want = Matrix3::new(0.0, 0.0, -1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 0.0);
    assert!((r.matrix() - want).abs().max() < 1e-12, "{r}");
    // A general case against the explicit product of the three matrices.
    let (a, b, c) = (0.3f64, -0.7f64, 1.1f64);
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, a.cos(), -a.sin(), 0.0, a.sin(), a.cos());
    let ry = Matrix3::new(b.cos(), 0.0, b.sin(), 0.0, 1.0, 0.0, -b.sin(), 0.0, b.cos());
    let rz = Matrix3::new(c.cos(), -c.sin(), 0.0, c.sin(), c.cos(), 0.0, 0.0, 0.0, 1.0);
    let got = rpy_rotation(a, b, c).to_rotation_matrix();
    assert!((got.matrix() - rz * ry * rx).abs().max() < 1e-12);
}

#[test]
fn fk_at_zero_matches_the_hand_computed_pose() {
    let m = fixture();
    let arm = m.chain("base", "gripper").unwrap();
    assert_eq!(arm.dof(), 6);
    let t = arm.forward(&[0.0; 6]).unwrap();
    // p = t1 + R1 (t2 + R2 (t3 + R3 (t4 + t5 + t6))), R1 = Rz(π)Ry(π/2), R2 = R3 = Rz(-π).
    assert!(
        close(t.translation.vector, Vector3::new(0.1106, 0.0, 0.1735), TOL),
        "{}",
        t.translation
    );
    let r = t.rotation.to_rotation_matrix();
    let want = Matrix3::new(0.0, 0.0, -1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 0.0);
    assert!((r.matrix() - want).abs().max() < 1e-3, "{r}");
}

#[test]
fn fk_with_one_joint_at_90_degrees() {
    let m = fixture();
    let arm = m.chain("base", "gripper").unwrap();
    // joint1's axis (-1, 0, 0) is the base z axis: the gripper turns 90° about z.
    let t = arm.forward(&[FRAC_PI_2, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    assert!(
        close(t.translation.vector, Vector3::new(0.0, 0.1106, 0.1735), TOL),
        "{}",
        t.translation
    );
    // Gripper z axis: (-1, 0, 0) at zero, Rz(90°)·that = (0, -1, 0).
    assert!(close(
        t.rotation * Vector3::z(),
        Vector3::new(0.0, -1.0, 0.0),
        1e-3
    ));
    // joint6 turns about the gripper's own z: the origin stays, x and y turn.
    let t6 = arm.forward(&[0.0, 0.0, 0.0, 0.0, 0.0, FRAC_PI_2]).unwrap();
    assert!(close(
        t6.translation.vector,
        Vector3::new(0.1106, 0.0, 0.1735),
        TOL
    ));
    assert!(close(
        t6.rotation * Vector3::z(),
        Vector3::new(-1.0, 0.0, 0.0),
        1e-3
    ));
    // joint2 (axis +y of link2): by hand, the point below it swings about link2's y.
    // In link1: p = t2 + R2·Ry(q)·(t3 + R3 s), s = t4+t5+t6 = (-0.06, -0.0349, -0.3546);
    // t3 + R3 s = (0.06, -0.0339, -0.0906); Ry(90°)(x,y,z) = (z, y, -x) = (-0.0906, -0.0339, -0.06);
    // R2 = Rz(-π): (0.0906, 0.0339, -0.06); + t2 = (0.0451, 0, -0.08);
    // R1 (x,y,z) = (-z, -y, -x) = (0.08, 0, -0.0451); + t1 = (0.08, 0, 0.0229).
    let t2 = arm.forward(&[0.0, FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]).unwrap();
    assert!(
        close(t2.translation.vector, Vector3::new(0.08, 0.0, 0.0229), TOL),
        "{}",
        t2.translation
    );
}

#[test]
fn fingers_are_prismatic_and_map_to_the_gripper_command() {
    let m = fixture();
    let f = m.joint("finger_left").unwrap();
    assert_eq!(f.kind, JointKind::Prismatic);
    assert_eq!((f.lower, f.upper), (-0.047, 0.0));
    let tip = m.chain("base", "tip_left").unwrap();
    assert_eq!(tip.dof(), 7);
    // Tip at zero: gripper pose · (-0.024, 0.0445, -0.0567) = (0.1673, -0.0445, 0.1975).
    let open = tip.forward(&[0.0; 7]).unwrap();
    assert!(close(
        open.translation.vector,
        Vector3::new(0.1673, -0.0445, 0.1975),
        TOL
    ));
    // Closed (gripper 0): finger at -0.041 m along its +y, which is base +y here.
    let mut q = [0.0; 7];
    q[6] = gripper_to_finger(0.0);
    assert!((q[6] + 0.041).abs() < 1e-12);
    let closed = tip.forward(&q).unwrap();
    assert!(close(
        closed.translation.vector,
        Vector3::new(0.1673, -0.0035, 0.1975),
        TOL
    ));
    assert_eq!(gripper_to_finger(1.0), 0.0);
    assert!((finger_to_gripper(gripper_to_finger(0.25)) - 0.25).abs() < 1e-12);
    assert!(finger_to_gripper(-1.0) == 0.0 && finger_to_gripper(0.5) == 1.0);
}

#[test]
fn shipped_station_arms_face_each_other() {
    let m = station();
    let zero = [0.0; 6];
    let left = m
        .chain("world", "left_gripper")
        .unwrap()
        .forward(&zero)
        .unwrap();
    let right = m
        .chain("world", "right_gripper")
        .unwrap()
        .forward(&zero)
        .unwrap();
    // Left base at x = -0.42; right base at x = +0.42 turned by π about z.
    assert!(
        close(
            left.translation.vector,
            Vector3::new(-0.42 + 0.1106, 0.0, 0.1735),
            TOL
        ),
        "{}",
        left.translation
    );
    assert!(
        close(
            right.translation.vector,
            Vector3::new(0.42 - 0.1106, 0.0, 0.1735),
            TOL
        ),
        "{}",
        right.translation
    );
    // Mirror images through the plane x = 0 (and y → -y by the yaw).
    let p = Point3::new(0.01, 0.02, 0.03);
    let (a, b) = (left * p, right * p);
    assert!((a.x + b.x).abs() < TOL && (a.y + b.y).abs() < TOL && (a.z - b.z).abs() < TOL);

    let layout = ActionLayout::yam_bimanual(&m).unwrap();
    assert_eq!(layout.len(), 14);
    assert_eq!(layout.name(0), "left_joint1");
    assert_eq!(layout.name(6), "left_gripper");
    assert_eq!(layout.name(13), "right_gripper");
    assert_eq!((layout.lower[1], layout.upper[1]), (0.0, 3.6652));
    assert_eq!((layout.lower[6], layout.upper[6]), (0.0, 1.0));
    // URDF limits as written (rounded to 1e-4 rad), not π/2.
    let (lo, hi) = (layout.lower[10], layout.upper[10]);
    assert!((lo + 1.693).abs() < 1e-12 && (hi - FRAC_PI_2).abs() < 1e-4);
}

#[test]
fn model_errors_are_clear() {
    let m = fixture();
    assert!(matches!(m.joint("nope"), Err(Error::Model(s)) if s.contains("nope")));
    assert!(matches!(m.chain("base", "nope"), Err(Error::Model(_))));
    assert!(matches!(m.chain("gripper", "base"), Err(Error::Model(s)) if s.contains("not below")));
    let arm = m.chain("base", "gripper").unwrap();
    assert!(matches!(
        arm.forward(&[0.0; 5]),
        Err(Error::InvalidInput(_))
    ));
    assert!(matches!(
        RobotModel::from_urdf_str("<robot"),
        Err(Error::Urdf(_))
    ));
    let zero_axis = r#"<robot name="r"><link name="a"/><link name="b"/>
        <joint name="j" type="revolute"><parent link="a"/><child link="b"/>
        <axis xyz="0 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"#;
    assert!(
        matches!(RobotModel::from_urdf_str(zero_axis), Err(Error::Model(s)) if s.contains("zero axis"))
    );
    let inverted = zero_axis
        .replace("0 0 0", "0 0 1")
        .replace("lower=\"-1\" upper=\"1\"", "lower=\"1\" upper=\"-1\"");
    assert!(
        matches!(RobotModel::from_urdf_str(&inverted), Err(Error::Model(s)) if s.contains("above"))
    );
}

fn guard() -> ActionGuard {
    let layout = ActionLayout::yam_bimanual(&station()).unwrap();
    // 3 rad/s and 2 gripper-units/s at 30 Hz: 0.1 rad and 1/15 per step.
    ActionGuard::from_config(
        layout,
        &GuardConfig {
            max_joint_velocity: 3.0,
            max_gripper_velocity: 2.0,
            dt_s: 1.0 / 30.0,
        },
    )
    .unwrap()
}

fn home() -> [f32; 14] {
    let arm = [0.0, 1.047, 1.047, 0.0, 0.0, 0.0, 1.0];
    let mut a = [0.0f32; 14];
    a[..7].copy_from_slice(&arm);
    a[7..].copy_from_slice(&arm);
    a
}

#[test]
fn guard_clamps_position_and_reports_it() {
    let g = guard();
    let mut a = home();
    assert!(g.apply(&mut a, None).unwrap().is_clean());
    assert_eq!(a, home());
    a[1] = -0.5; // left_joint2 below its lower limit 0
    a[13] = 1.5; // right gripper above 1
    let r = g.apply(&mut a, None).unwrap();
    assert_eq!(r.clamps.len(), 2);
    assert_eq!(
        (
            r.clamps[0].name.as_str(),
            r.clamps[0].applied,
            r.clamps[0].requested
        ),
        ("left_joint2", 0.0, -0.5)
    );
    assert!(r.clamps[0].reason.position && !r.clamps[0].reason.velocity);
    assert_eq!(
        (r.clamps[1].name.as_str(), r.clamps[1].applied),
        ("right_gripper", 1.0)
    );
    assert!((r.max_amount() - 0.5).abs() < 1e-6);
    assert_eq!((a[1], a[13]), (0.0, 1.0));
}

#[test]
fn guard_limits_velocity_per_step() {
    let g = guard();
    let prev = home();
    let mut a = prev;
    a[0] += 0.05; // within 0.1 rad/step
    a[3] += 0.5; // left_joint4: too fast
    a[6] -= 0.5; // left gripper: too fast (max 1/15 per step)
    let r = g.apply(&mut a, Some(&prev)).unwrap();
    assert_eq!(
        r.clamps.iter().map(|c| c.dim).collect::<Vec<_>>(),
        vec![3, 6]
    );
    assert!(
        r.clamps
            .iter()
            .all(|c| c.reason.velocity && !c.reason.position)
    );
    assert!((a[3] - 0.1).abs() < 1e-6, "{}", a[3]);
    assert!((a[6] - (1.0 - 1.0 / 15.0)).abs() < 1e-6);
    assert!((a[0] - 0.05).abs() < 1e-7);
}

#[test]
fn guard_holds_on_nan_and_guards_whole_chunks() {
    let g = guard();
    let prev = home();
    let mut a = prev;
    a[2] = f32::NAN;
    a[9] = f32::INFINITY;
    let r = g.apply(&mut a, Some(&prev)).unwrap();
    assert_eq!(r.clamps.len(), 2);
    assert!(r.clamps.iter().all(|c| c.reason.non_finite));
    assert_eq!(a, prev, "non-finite dims hold the previous command");

    // A chunk that jumps 1 rad on left_joint1 at once: each row moves at most 0.1 rad.
    let mut chunk = Vec::new();
    for _ in 0..4 {
        let mut row = home();
        row[0] = 1.0;
        chunk.extend_from_slice(&row);
    }
    let r = g.apply_chunk(&mut chunk, Some(&prev)).unwrap();
    let j1: Vec<f32> = chunk.chunks(14).map(|row| row[0]).collect();
    for (k, v) in j1.iter().enumerate() {
        assert!((v - 0.1 * (k as f32 + 1.0)).abs() < 1e-5, "row {k}: {v}");
    }
    assert_eq!(
        r.clamps.iter().map(|c| c.step).collect::<Vec<_>>(),
        vec![0, 1, 2, 3]
    );

    assert!(matches!(
        g.apply(&mut [0.0; 13], None),
        Err(Error::InvalidInput(_))
    ));
    assert!(matches!(
        g.apply_chunk(&mut [0.0; 15], None),
        Err(Error::InvalidInput(_))
    ));
    let bad = GuardConfig {
        max_joint_velocity: -1.0,
        max_gripper_velocity: 1.0,
        dt_s: 0.03,
    };
    assert!(ActionGuard::from_config(g.layout().clone(), &bad).is_err());
}
