"""The generated station: MJCF and URDF agree, and both follow robottt/sim/yam.py."""

import mujoco
import numpy as np
import pytest
from robottt.sim import assets, yam
from robottt.sim.urdf import UrdfModel


def test_generated_files_are_up_to_date():
    assert assets.MJCF_PATH.read_text() == assets.station_mjcf(), (
        "run `python -m robottt.sim.assets`"
    )
    assert assets.URDF_PATH.read_text() == assets.station_urdf(), (
        "run `python -m robottt.sim.assets`"
    )


def _random_q(rng):
    lo, hi = yam.joint_limits()
    return rng.uniform(lo, hi)


def test_mujoco_and_urdf_fk_agree():
    model = mujoco.MjModel.from_xml_path(str(assets.MJCF_PATH))
    data = mujoco.MjData(model)
    urdf = UrdfModel(assets.URDF_PATH)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(25):
        q = _random_q(rng)
        names = {}
        for k, side in enumerate(yam.SIDES):
            arm = q[7 * k : 7 * k + 6]
            finger = yam.gripper_to_finger(q[7 * k + 6])
            for j, v in zip(yam.ARM_JOINTS, arm):
                names[f"{side}_{j.name}"] = v
            for fj in yam.FINGER_JOINTS:
                names[f"{side}_{fj.name}"] = finger
        for name, v in names.items():
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = v
        mujoco.mj_kinematics(model, data)
        for side in yam.SIDES:
            t = urdf.link_pose(f"{side}_ee", names)
            site = data.site(f"{side}_ee")
            np.testing.assert_allclose(site.xpos, t[:3, 3], atol=1e-6)
            np.testing.assert_allclose(site.xmat.reshape(3, 3), t[:3, :3], atol=1e-6)
            for link in ("link3", "gripper", "tip_left", "tip_right"):
                tl = urdf.link_pose(f"{side}_{link}", names)
                body = data.body(f"{side}_{link}")
                np.testing.assert_allclose(body.xpos, tl[:3, 3], atol=1e-6)
                np.testing.assert_allclose(body.xmat.reshape(3, 3), tl[:3, :3], atol=1e-6)
                checked += 1
    assert checked == 25 * 2 * 4


def test_urdf_names_limits_and_masses():
    urdf = UrdfModel(assets.URDF_PATH)
    for side in yam.SIDES:
        assert f"{side}_ee" in urdf.links and f"{side}_base" in urdf.links
        for j in yam.ARM_JOINTS + yam.FINGER_JOINTS:
            uj = urdf.joints[f"{side}_{j.name}"]
            assert (uj.lower, uj.upper) == (j.lower, j.upper)
    # docs/design.md §7 limits in degrees.
    lo, hi = yam.joint_limits()
    np.testing.assert_allclose(np.degrees(lo[:6]), [-150, 0, 0, -97, -90, -120], atol=0.05)
    np.testing.assert_allclose(np.degrees(hi[:6]), [180, 210, 180, 90, 90, 120], atol=0.05)
    model = mujoco.MjModel.from_xml_path(str(assets.MJCF_PATH))
    arm_mass = sum(
        model.body(f"left_{link}").mass[0]
        for link in ("base", "link1", "link2", "link3", "link4", "link5")
    )
    assert arm_mass == pytest.approx(4.292, abs=1e-3)


def test_actuator_gains_follow_the_motors():
    model = mujoco.MjModel.from_xml_path(str(assets.MJCF_PATH))
    for side in yam.SIDES:
        for j in yam.ARM_JOINTS:
            a = model.actuator(f"{side}_{j.name}")
            m = yam.MOTORS[j.motor]
            assert a.gainprm[0] == pytest.approx(m.kp)
            assert a.biasprm[2] == pytest.approx(-m.kv)
            np.testing.assert_allclose(a.ctrlrange, [j.lower, j.upper])


def test_gripper_mapping_round_trips():
    for g in np.linspace(0, 1, 11):
        assert yam.finger_to_gripper(yam.gripper_to_finger(g)) == pytest.approx(g)
    assert yam.gripper_to_finger(1.0) == 0.0
    assert yam.gripper_to_finger(0.0) == pytest.approx(-0.041)


def test_offscreen_size_is_checked():
    with pytest.raises(ValueError, match="offscreen"):
        assets.station_mjcf(offscreen=4)
