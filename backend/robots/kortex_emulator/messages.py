"""Message classes shaped like Kinova's ``kortex_api`` protobuf messages, with slots.

Only the messages and fields the Gen3 driver uses exist here, under the names of
the Kortex API reference (``Base_pb2``, ``BaseCyclic_pb2``, ``Common_pb2``,
``Session_pb2``). Every class has ``__slots__``: a misspelt field raises
``AttributeError`` instead of being silently ignored, and assigning to a message
field (``cmd.twist = ...``) raises as protobuf does. Scalars are type-checked as
protobuf checks them (a str into a float field raises ``TypeError``).

Units as documented by Kinova: ``TwistCommand.twist.linear_*`` m/s,
``twist.angular_*`` deg/s, ``duration`` ms; ``BaseFeedback.tool_pose_*`` m and
``tool_pose_theta_*`` deg (Euler angles), ``tool_twist_linear_*`` m/s,
``tool_twist_angular_*`` deg/s; ``ActuatorFeedback.position`` deg in [0, 360),
``velocity`` deg/s; the gripper's ``MotorFeedback.position`` 0-100 % (0 open).

Uncertain and marked so: the enum *values* below (the driver uses only the names;
the contract test in ``tests/robots/test_kortex_contract.py`` compares names and
values with the real package where it is installed), and whether ``ArmState``
lives in ``Common_pb2`` (it is declared in Kortex's ``Common.proto`` as far as we
know; the driver reads it from there).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, ClassVar


class Repeated:
    """Field spec: a repeated message field of ``cls``."""

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls


class RepeatedField(list[Any]):
    """A repeated message field: ``add()`` appends a new element and returns it."""

    def __init__(self, cls: type[Message]) -> None:
        super().__init__()
        self._cls = cls

    def add(self) -> Any:
        """Append a new, default element and return it (protobuf's ``add``)."""
        item = self._cls()
        self.append(item)
        return item


class Message:
    """A protobuf-like message: defaults for every field, no other attribute possible."""

    __slots__ = ()
    #: Field name -> default: a scalar (its type is the field's), a Message subclass
    #: (a nested message) or ``Repeated(cls)``.
    FIELDS: ClassVar[dict[str, Any]] = {}

    def __init__(self, **values: Any) -> None:
        for name, spec in self.FIELDS.items():
            if isinstance(spec, Repeated):
                object.__setattr__(self, name, RepeatedField(spec.cls))
            elif isinstance(spec, type) and issubclass(spec, Message):
                object.__setattr__(self, name, spec())
            else:
                object.__setattr__(self, name, spec)
        for name, value in values.items():
            setattr(self, name, value)

    def __setattr__(self, name: str, value: Any) -> None:
        if name not in self.FIELDS:
            raise AttributeError(f"{type(self).__name__} has no field {name!r}")
        spec = self.FIELDS[name]
        if isinstance(spec, (Repeated, type)):
            raise AttributeError(
                f"assignment to the message field {type(self).__name__}.{name} is not allowed"
            )
        if isinstance(spec, bool):
            ok = isinstance(value, bool)
        elif isinstance(spec, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(spec, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        else:
            ok = isinstance(value, type(spec))
        if not ok:
            raise TypeError(
                f"{type(self).__name__}.{name}: {value!r} has type {type(value).__name__}, "
                f"expected {type(spec).__name__}"
            )
        object.__setattr__(self, name, float(value) if isinstance(spec, float) else value)

    if TYPE_CHECKING:  # fields are made per class; to the type checker, any name is one

        def __getattr__(self, name: str) -> Any: ...

    def __repr__(self) -> str:
        fields = ", ".join(f"{n}={getattr(self, n)!r}" for n in self.FIELDS)
        return f"{type(self).__name__}({fields})"


def _message(name: str, **fields: Any) -> type[Message]:
    return type(name, (Message,), {"__slots__": tuple(fields), "FIELDS": fields})


def _floats(*names: str) -> dict[str, float]:
    return dict.fromkeys(names, 0.0)


# --- Base_pb2 -------------------------------------------------------------------------
Twist = _message(
    "Twist", **_floats("linear_x", "linear_y", "linear_z", "angular_x", "angular_y", "angular_z")
)
TwistCommand = _message("TwistCommand", reference_frame=0, twist=Twist, duration=0)
ServoingModeInformation = _message("ServoingModeInformation", servoing_mode=0)
Finger = _message("Finger", finger_identifier=0, value=0.0)
Gripper = _message("Gripper", finger=Repeated(Finger))
GripperCommand = _message("GripperCommand", mode=0, gripper=Gripper, duration=0)
Pose = _message("Pose", **_floats("x", "y", "z", "theta_x", "theta_y", "theta_z"))

Base_pb2 = SimpleNamespace(
    Twist=Twist,
    TwistCommand=TwistCommand,
    ServoingModeInformation=ServoingModeInformation,
    Finger=Finger,
    Gripper=Gripper,
    GripperCommand=GripperCommand,
    Pose=Pose,
    # CartesianReferenceFrame (values uncertain; names from the API reference)
    CARTESIAN_REFERENCE_FRAME_UNSPECIFIED=0,
    CARTESIAN_REFERENCE_FRAME_MIXED=1,
    CARTESIAN_REFERENCE_FRAME_TOOL=2,
    CARTESIAN_REFERENCE_FRAME_BASE=3,
    # ServoingMode
    SERVOING_MODE_UNSPECIFIED=0,
    SINGLE_LEVEL_SERVOING=2,
    LOW_LEVEL_SERVOING=3,
    BYPASS_SERVOING=4,
    # GripperMode
    GRIPPER_MODE_UNSPECIFIED=0,
    GRIPPER_FORCE=1,
    GRIPPER_SPEED=2,
    GRIPPER_POSITION=3,
)

# --- Common_pb2 -----------------------------------------------------------------------
Common_pb2 = SimpleNamespace(
    # ArmState (values uncertain)
    ARMSTATE_UNSPECIFIED=0,
    ARMSTATE_BASE_INITIALIZATION=1,
    ARMSTATE_IDLE=2,
    ARMSTATE_INITIALIZATION=3,
    ARMSTATE_IN_FAULT=4,
    ARMSTATE_MAINTENANCE=5,
    ARMSTATE_SERVOING_LOW_LEVEL=6,
    ARMSTATE_SERVOING_READY=7,
    ARMSTATE_SERVOING_PLAYING_SEQUENCE=8,
    ARMSTATE_SERVOING_MANUALLY_CONTROLLED=9,
)

# --- BaseCyclic_pb2 (and the interconnect / gripper feedback it nests) -------------------
BaseFeedback = _message(
    "BaseFeedback",
    active_state=0,
    fault_bank_a=0,
    fault_bank_b=0,
    warning_bank_a=0,
    warning_bank_b=0,
    **_floats(
        "tool_pose_x",
        "tool_pose_y",
        "tool_pose_z",
        "tool_pose_theta_x",
        "tool_pose_theta_y",
        "tool_pose_theta_z",
        "tool_twist_linear_x",
        "tool_twist_linear_y",
        "tool_twist_linear_z",
        "tool_twist_angular_x",
        "tool_twist_angular_y",
        "tool_twist_angular_z",
    ),
)
ActuatorFeedback = _message(
    "ActuatorFeedback", fault_bank_a=0, fault_bank_b=0, **_floats("position", "velocity", "torque")
)
MotorFeedback = _message("MotorFeedback", **_floats("position", "velocity"))
GripperFeedback = _message("GripperFeedback", motor=Repeated(MotorFeedback))
# InterconnectCyclic's Feedback: ``gripper_feedback`` is a member of the oneof
# ``oneof_tool_feedback``. Protobuf's Python API reads a oneof member by its own name
# (``interconnect.gripper_feedback``); the oneof's name is not an attribute, and here
# reading ``interconnect.oneof_tool_feedback`` raises AttributeError as it would there.
InterconnectFeedback = _message("InterconnectFeedback", gripper_feedback=GripperFeedback)
Feedback = _message(
    "Feedback",
    base=BaseFeedback,
    actuators=Repeated(ActuatorFeedback),
    interconnect=InterconnectFeedback,
)

BaseCyclic_pb2 = SimpleNamespace(
    Feedback=Feedback, BaseFeedback=BaseFeedback, ActuatorFeedback=ActuatorFeedback
)

# --- Session_pb2 ----------------------------------------------------------------------
CreateSessionInfo = _message(
    "CreateSessionInfo",
    username="",
    password="",
    session_inactivity_timeout=0,
    connection_inactivity_timeout=0,
)
Session_pb2 = SimpleNamespace(CreateSessionInfo=CreateSessionInfo)

#: What the contract test compares with the real package: (module, message, its fields).
#: ``InterconnectFeedback`` is InterconnectCyclic_pb2.Feedback, ``GripperFeedback`` and
#: ``MotorFeedback`` are GripperCyclic_pb2's ``Feedback`` and ``MotorFeedback``.
CONTRACT: tuple[tuple[str, str, type[Message]], ...] = (
    ("Base_pb2", "Twist", Twist),
    ("Base_pb2", "TwistCommand", TwistCommand),
    ("Base_pb2", "ServoingModeInformation", ServoingModeInformation),
    ("Base_pb2", "Finger", Finger),
    ("Base_pb2", "Gripper", Gripper),
    ("Base_pb2", "GripperCommand", GripperCommand),
    ("Base_pb2", "Pose", Pose),
    ("BaseCyclic_pb2", "Feedback", Feedback),
    ("BaseCyclic_pb2", "BaseFeedback", BaseFeedback),
    ("BaseCyclic_pb2", "ActuatorFeedback", ActuatorFeedback),
    ("InterconnectCyclic_pb2", "Feedback", InterconnectFeedback),
    ("GripperCyclic_pb2", "Feedback", GripperFeedback),
    ("GripperCyclic_pb2", "MotorFeedback", MotorFeedback),
    ("Session_pb2", "CreateSessionInfo", CreateSessionInfo),
)
