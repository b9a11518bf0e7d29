"""Joint angles: any finite angle on a continuous joint; degrees only where the angles cannot be radians."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from conftest import CALIB_DIR, build_tiny_session, write_tiny_images

from posegraph_map import cli
from posegraph_map.errors import InputError
from posegraph_map.geometry import euler_from_matrix
from posegraph_map.joint_units import fk_rule, limit_rule
from posegraph_map.kinematics import load_arm
from posegraph_map.session import load_session, validate_session, write_session

JACO2 = load_arm("kinova-j2n6s300")
# The row issue 12 quotes from an independent session (JACO2's continuous joints after several turns)
ISSUE_ROW_RAD = np.array([5.42, 4.27, 1.62, -2.03, 3.99, 13.25])
MOVEIT_HOME_RAD = np.array([4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233])  # ../shared/FACTS.md


def test_jaco2_model_lists_continuous_joints_and_limits_from_the_urdf():
    assert [j.continuous for j in JACO2.joints] == [True, False, False, True, True, True]
    assert JACO2.joints[1].lower_rad == pytest.approx(math.radians(47)) and JACO2.joints[1].upper_rad == pytest.approx(math.radians(313))
    assert JACO2.joints[2].lower_rad == pytest.approx(math.radians(19)) and JACO2.joints[2].upper_rad == pytest.approx(math.radians(341))
    # MoveIt's home configuration is inside the limits (the limits use the same zero as the DH table)
    assert limit_rule(JACO2, MOVEIT_HOME_RAD) is None


def test_forward_many_is_forward_of_every_row():
    q = np.random.default_rng(3).uniform(-20, 20, (7, 6))
    many = JACO2.forward_many(q)
    for k in range(len(q)):
        np.testing.assert_allclose(many[k], JACO2.forward(q[k]), atol=1e-12)


def _session_with_joints(root, q_rows, arm=JACO2, degree_rows=()):
    """A tiny session whose joint columns are ``q_rows``; the reported hand pose is FK of them read as radians
    (for the rows in ``degree_rows``, FK of them read as degrees: a controller that wrote degrees)."""
    session = build_tiny_session(root, n_captures=len(q_rows), with_joints=True)
    for k, (c, q) in enumerate(zip(session.captures, q_rows)):
        c.joints_rad = np.asarray(q, dtype=float)
        T = arm.forward(np.radians(q) if k in degree_rows else q)
        c.hand_xyz_m, c.hand_angles_rad = T[:3, 3].copy(), euler_from_matrix(T[:3, :3], session.orientation)
    write_tiny_images(session)
    write_session(session, root)
    return root


def test_multi_turn_continuous_joints_are_accepted_and_mean_the_same_pose(tmp_path):
    turned = MOVEIT_HOME_RAD + 2 * math.pi * np.array([3, 0, 0, -2, 5, 2])  # q6 = 13.89 rad, q5 = 32.9 rad
    root = _session_with_joints(tmp_path / "s", [ISSUE_ROW_RAD, MOVEIT_HOME_RAD, turned])
    session = load_session(root)
    assert validate_session(session)["joint_columns"] is True
    np.testing.assert_allclose(session.captures[2].joints_rad, turned)
    np.testing.assert_allclose(session.T_base_hand_fk(session.captures[2]), session.T_base_hand_fk(session.captures[1]), atol=1e-9)
    assert cli.main(["validate", str(root)]) == 0


def test_spec_example_of_13_25_rad_is_accepted(tmp_path):
    q = MOVEIT_HOME_RAD.copy()
    q[5] = 13.25
    root = _session_with_joints(tmp_path / "s", [MOVEIT_HOME_RAD, q])
    assert load_session(root).captures[1].joints_rad[5] == 13.25


def test_degrees_on_a_limited_joint_are_refused_by_the_limit_rule(tmp_path, capsys):
    root = _session_with_joints(tmp_path / "s", [MOVEIT_HOME_RAD, np.degrees(MOVEIT_HOME_RAD)], degree_rows=(1,))
    with pytest.raises(InputError) as info:
        load_session(root)
    message = str(info.value)
    assert "captures.csv: line 3 (id 1)" in message
    assert "q2 = 167.58 is outside joint 2's range 0.820..5.463 rad but inside 47..313 deg" in message
    assert "rule: joint limits" in message
    assert cli.main(["validate", str(root)]) == 2
    assert capsys.readouterr().err.strip() == f"error: {message}"


def _arm_without_limits(root):
    data = yaml.safe_load((CALIB_DIR / "jaco2_j2n6s300.yaml").read_text())
    for joint in data["joints"]:
        joint.pop("limits_rad", None)
        joint.pop("continuous", None)
    (root / "plain_arm.yaml").write_text(yaml.safe_dump(data))
    text = (root / "session.yaml").read_text()
    (root / "session.yaml").write_text(text.replace("model: kinova-j2n6s300", "model: plain_arm.yaml"))


def test_degrees_are_refused_by_forward_kinematics_when_the_model_has_no_limits(tmp_path):
    root = _session_with_joints(tmp_path / "s", [MOVEIT_HOME_RAD, np.degrees(MOVEIT_HOME_RAD)], degree_rows=(1,))
    _arm_without_limits(root)
    with pytest.raises(InputError) as info:
        load_session(root)
    message = str(info.value)
    assert "line 3 (id 1)" in message and "rule: forward kinematics" in message
    assert "read as degrees" in message


def test_no_rule_fires_without_evidence(tmp_path):
    # degrees-looking numbers, but the reported pose matches neither reading and the model has no limits: accepted
    q_deg = np.degrees(MOVEIT_HOME_RAD)
    other = MOVEIT_HOME_RAD + np.array([0.5, 0.3, -0.2, 0.4, 0.1, 0.0])
    root = _session_with_joints(tmp_path / "s", [MOVEIT_HOME_RAD, other])
    session = load_session(root)
    session.captures[1].joints_rad = q_deg  # the reported pose stays FK(other)
    write_session(session, root, overwrite=True)
    _arm_without_limits(root)
    plain = load_session(root).load_arm()
    assert load_session(root).captures[1].joints_rad[1] == pytest.approx(q_deg[1])
    # the rules themselves, directly
    assert limit_rule(plain, q_deg) is None
    assert fk_rule(plain, q_deg, JACO2.forward(other)) is None
    assert "rule: forward kinematics" in fk_rule(plain, q_deg, JACO2.forward(MOVEIT_HOME_RAD))
    assert fk_rule(plain, MOVEIT_HOME_RAD, JACO2.forward(MOVEIT_HOME_RAD)) is None  # radians that match: fine


def test_limited_joint_outside_its_range_either_way_is_accepted():
    q = MOVEIT_HOME_RAD.copy()
    q[1] = -0.4  # below 0.82 rad, and -0.4 deg is below 47 deg too: no evidence of degrees
    assert limit_rule(JACO2, q) is None
    q[1] = 46.0  # 46 deg: within the 3 deg margin below joint 2's 47 deg limit
    assert "rule: joint limits" in limit_rule(JACO2, q)


def test_limits_in_an_arm_file_are_checked(tmp_path):
    from posegraph_map.kinematics import load_arm as load

    data = yaml.safe_load((CALIB_DIR / "jaco2_j2n6s300.yaml").read_text())
    data["joints"][1]["limits_rad"] = [2.0, 1.0]
    (tmp_path / "a.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match=r"joints\[1\]: limits_rad must be two finite numbers, lower first"):
        load(tmp_path / "a.yaml")
    data["joints"][1]["limits_rad"] = [1.0, 2.0]
    data["joints"][1]["continuous"] = True
    (tmp_path / "a.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="a continuous joint has no limits_rad"):
        load(tmp_path / "a.yaml")
