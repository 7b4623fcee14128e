"""Kortex's tool pose conventions and SoA Lab's TCP frame, in both directions.

Kortex reports the tool's orientation as Euler angles ``theta_x, theta_y, theta_z``
in degrees, which we read as Kinova's documented extrinsic X-Y-Z (Tait-Bryan)
sequence: ``R = Rz(theta_z) @ Ry(theta_y) @ Rx(theta_x)`` (base frame <- tool frame).
Uncertain, and marked: that the sequence is extrinsic XYZ (it is what Kinova's
user guide describes; a lab can check it with the Kinova web app's pose readout).

Frames: Kinova's tool frame has its z axis out of the flange (the approach axis);
SoA Lab's TCP frame (the twin's ``tcp`` site) has x as the approach axis and y as
the fingers' closing axis. ``R_TOOL_TCP`` is the fixed rotation between them: SoA's
x = tool z, SoA's y = tool x, SoA's z = tool y. With it, the twin's start
orientation (the identity: fingers forward, closing along base y) is the Kortex
pose ``theta = (90, 0, 90)`` deg. Uncertain: which of the tool's x and y is the
2F-85's closing axis (it changes only the reported roll; the driver holds the
orientation measured at a trial's start, whatever it is).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: SoA Lab's TCP axes in Kortex tool coordinates (columns): R_base_tcp = R_base_tool @ this.
R_TOOL_TCP: FloatArray = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
R_TOOL_TCP.flags.writeable = False


def euler_xyz_deg_to_matrix(theta_x: float, theta_y: float, theta_z: float) -> FloatArray:
    """``Rz(theta_z) @ Ry(theta_y) @ Rx(theta_x)`` from angles in degrees ((3, 3))."""
    a, b, c = math.radians(theta_x), math.radians(theta_y), math.radians(theta_z)
    ca, sa, cb, sb, cc, sc = (
        math.cos(a),
        math.sin(a),
        math.cos(b),
        math.sin(b),
        math.cos(c),
        math.sin(c),
    )
    return np.array(
        [
            [cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa],
            [sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa],
            [-sb, cb * sa, cb * ca],
        ]
    )


def matrix_to_euler_xyz_deg(r: npt.ArrayLike) -> tuple[float, float, float]:
    """The extrinsic XYZ Euler angles (deg) of rotation matrix ``r``; inverse of the above.

    At ``theta_y = +-90`` deg (gimbal lock) ``theta_x`` is set to 0 and the rotation
    is carried by ``theta_z``.
    """
    m = np.asarray(r, dtype=float).reshape(3, 3)
    sb = -m[2, 0]
    b = math.asin(max(-1.0, min(1.0, sb)))
    if abs(sb) < 1.0 - 1e-9:
        a = math.atan2(m[2, 1], m[2, 2])
        c = math.atan2(m[1, 0], m[0, 0])
    else:  # gimbal lock: only theta_z -/+ theta_x is defined
        a = 0.0
        c = math.atan2(-m[0, 1], m[1, 1])
    return math.degrees(a), math.degrees(b), math.degrees(c)


def tool_pose_to_tcp_quat(theta_x: float, theta_y: float, theta_z: float) -> FloatArray:
    """SoA Lab's TCP orientation (w, x, y, z; base frame) from a Kortex tool pose (deg)."""
    r = euler_xyz_deg_to_matrix(theta_x, theta_y, theta_z) @ R_TOOL_TCP
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, r.reshape(9))
    return quat


def tcp_matrix_to_tool_pose(r_base_tcp: npt.ArrayLike) -> tuple[float, float, float]:
    """The Kortex tool pose angles (deg) of SoA Lab's TCP orientation ``r_base_tcp`` (3, 3)."""
    r = np.asarray(r_base_tcp, dtype=float).reshape(3, 3) @ R_TOOL_TCP.T
    return matrix_to_euler_xyz_deg(r)


def rotation_vector(quat_target: npt.ArrayLike, quat_now: npt.ArrayLike) -> FloatArray:
    """The rotation (rad, base frame, (3,)) taking ``quat_now`` to ``quat_target`` (w, x, y, z).

    Its direction is the axis, its norm the angle (at most pi): the angular velocity
    that, held for one second, turns the TCP from now to the target.
    """
    qn = np.asarray(quat_now, dtype=float)
    conj = np.array([qn[0], -qn[1], -qn[2], -qn[3]])
    err = np.empty(4)
    mujoco.mju_mulQuat(err, np.asarray(quat_target, dtype=float), conj)
    if err[0] < 0.0:
        err = -err
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, err, 1.0)
    return v
