"""URDF forward kinematics against an independent DH computation; Jacobians against finite differences."""

import numpy as np
import pinocchio as pin
import pytest

from cell.robot.description import aubo_i5, dh_flange_pose
from cell.robot.urdf import to_urdf


def test_urdf_fk_matches_dh_table(model):
    """The URDF's flange pose equals the modified-DH table's at random configurations (1e-6 m)."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(model.lower_rad, model.upper_rad)
        T_urdf = model.fk(q, "flange").homogeneous
        T_dh = dh_flange_pose(q)
        assert np.abs(T_urdf[:3, 3] - T_dh[:3, 3]).max() < 1e-6
        assert np.abs(T_urdf[:3, :3] - T_dh[:3, :3]).max() < 1e-9


def test_zero_configuration_matches_vendor_figure(model):
    """At q = 0 the flange is at (0, -0.2155, 1.0085) m, arm upright."""
    p = model.fk(np.zeros(6), "flange").translation
    assert p == pytest.approx([0.0, -0.2155, 1.0085], abs=1e-9)


def test_tcp_is_tool_offset_along_flange_z(model):
    """The TCP lies on the flange axis at body + finger length - inset."""
    rng = np.random.default_rng(1)
    g = model.description.gripper
    for _ in range(20):
        q = rng.uniform(model.lower_rad, model.upper_rad)
        Tf, Tt = model.fk(q, "flange"), model.fk(q, "tcp")
        assert np.allclose(Tt.translation, Tf.translation + g.tcp_offset_m * Tf.rotation[:, 2], atol=1e-12)
        assert np.allclose(Tt.rotation, Tf.rotation)


def test_jacobian_matches_finite_differences(model):
    """The TCP Jacobian (world-aligned) equals central finite differences of FK."""
    rng = np.random.default_rng(2)
    eps = 1e-6
    for _ in range(20):
        q = rng.uniform(model.lower_rad * 0.9, model.upper_rad * 0.9)
        J = model.jacobian(q)
        T0 = model.fk(q)
        num = np.zeros((6, 6))
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = eps
            Tp, Tm = model.fk(q + dq), model.fk(q - dq)
            num[:3, i] = (Tp.translation - Tm.translation) / (2 * eps)
            num[3:, i] = pin.log3(Tp.rotation @ Tm.rotation.T) / (2 * eps)
        assert np.abs(J - num).max() < 1e-6, T0


def test_urdf_carries_limits_and_gripper():
    """The URDF has the six arm joints with the configured limits, two finger joints and the TCP link."""
    desc = aubo_i5()
    text = to_urdf(desc)
    model = pin.buildModelFromXML(text)
    assert model.nq == 8
    names = list(model.names)
    for j in desc.arm_joints:
        jid = model.getJointId(j)
        assert np.isclose(model.upperPositionLimit[model.joints[jid].idx_q], np.radians(175))
        assert model.velocityLimit[model.joints[jid].idx_v] > 0
    assert "finger_left_joint" in names and "finger_right_joint" in names
    assert model.existFrame("tcp")
