"""One control tick, as recorded: what came in, what was decided, what the arm did."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(slots=True)
class Sample:  # not frozen: a frozen init costs 4x, at 500 Hz
    """The record of one control tick.

    Times are in seconds on the loop's clock; vectors are in the robot's base
    frame (x forward, y left, z up). ``a_user``, ``a_robot`` and ``a_out`` are
    TCP velocities in m/s, shape (3,): the user's command, the robot's command,
    and the command sent after arbitration, the goal rule and the safety
    limits. ``v_sent`` is what the driver reports it actually sent (during a
    grasp action too, when the grasp moves the arm); ``v_measured`` is the TCP
    velocity the robot measured at the start of the tick. ``theta_d``
    is the disagreement angle between ``a_out`` and ``a_user`` (rad; NaN when
    either is zero). Joystick axes and ``alpha`` are as read (the loop's alpha,
    fixed or dial: the *requested* alpha); ``alpha_used`` is the alpha Eq. 1 ran
    with (the agency cap may lower it; None: the requested one). ``input_age`` is
    the age of the input used (s; inf when there was none).
    """

    tick: int
    t: float
    alpha: float
    joy_x: float
    joy_y: float
    joy_twist: float
    grasp_button: bool
    input_age: float
    a_user: FloatArray
    a_robot: FloatArray
    a_out: FloatArray
    v_sent: FloatArray
    v_measured: FloatArray
    theta_d: float
    p_tcp: FloatArray
    quat_tcp: FloatArray
    q: FloatArray
    dq: FloatArray
    gripper_opening: float
    grasp_phase: str
    #: The newest input was older than the loop's input timeout (or absent): zero command.
    stale_input: bool
    #: The speed limit scaled the command down.
    speed_limited: bool
    #: The workspace box removed part of the command.
    workspace_limited: bool
    #: The goal rule (slow down and stop at the goal) changed the command.
    goal_limited: bool
    #: The emergency stop was engaged: zero command.
    estop: bool = False
    #: The trial was armed but had not started: the dial is live, the arm holds still.
    before_start: bool = False
    #: The alpha arbitration used (the agency cap's; None: ``alpha`` itself).
    alpha_used: float | None = None
    #: The agency cap bound: ``alpha_used`` is below the requested ``alpha``.
    alpha_capped: bool = False
    #: Goal inference's posterior over the trial's candidate goals, in their order (empty: off).
    goal_posterior: tuple[float, ...] = ()
    #: Index of the goal the robot assisted toward (None: off, or no goal confident enough).
    goal_inferred: int | None = None
    #: The task object's centre (m, (3,)) and orientation (w, x, y, z), when the driver
    #: knows them (the twin; None on the real arm).
    p_object: FloatArray | None = None
    quat_object: FloatArray | None = None
