"""Duck-typed ``kortex_api`` clients and connection classes over an ``EmulatedArm``.

The names and call shapes follow Kinova's Python examples: a ``TCPTransport``
(port 10000) or ``UDPTransport`` (port 10001) connected to the arm's address, a
``RouterClient(transport, error_callback)`` over it, a ``SessionManager(router)``
opening a session with ``Session_pb2.CreateSessionInfo``, and the service
clients ``BaseClient(router)`` and ``BaseCyclicClient(router)``.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from backend.robots.kortex_emulator.arm import EmulatedArm, KortexError
from backend.robots.kortex_emulator.messages import (
    Base_pb2,
    BaseCyclic_pb2,
    Common_pb2,
    CreateSessionInfo,
    Session_pb2,
)

TCP_PORT = 10000
UDP_PORT = 10001


def kortex_api(arm: EmulatedArm) -> SimpleNamespace:
    """A stand-in for the ``kortex_api`` package whose every connection reaches ``arm``."""

    class _Transport:
        port = 0
        kind = ""

        def __init__(self) -> None:
            self.address: str | None = None

        def connect(self, address: str, port: int) -> None:
            if port != self.port:
                raise KortexError(
                    f"{self.kind} transport: the arm listens on {self.port}, not {port}"
                )
            arm.check_connection(f"{self.kind} connect")
            self.address = address

        def disconnect(self) -> None:
            self.address = None

    class TCPTransport(_Transport):
        port, kind = TCP_PORT, "TCP"

    class UDPTransport(_Transport):
        port, kind = UDP_PORT, "UDP"

    class RouterClientSendOptions:
        __slots__ = ("andForget", "delay_ms", "timeout_ms")

        def __init__(self) -> None:
            self.andForget = False
            self.delay_ms = 0
            self.timeout_ms = 10_000

    class RouterClient:
        def __init__(self, transport: _Transport, errorCallback: Any = None) -> None:
            self.transport = transport
            arm.add_error_callback(errorCallback)

    class SessionManager:
        def __init__(self, router: RouterClient) -> None:
            self.router = router
            self.open = False

        def CreateSession(self, info: Any) -> None:  # noqa: N802
            if not isinstance(info, CreateSessionInfo):
                raise TypeError(f"CreateSession takes Session_pb2.CreateSessionInfo, got {info!r}")
            if self.router.transport.address is None:
                raise KortexError("CreateSession: the transport is not connected")
            if (info.username, info.password) != (arm.config.username, arm.config.password):
                raise KortexError("CreateSession: wrong username or password")
            if info.session_inactivity_timeout <= 0 or info.connection_inactivity_timeout <= 0:
                raise KortexError("CreateSession: set both inactivity timeouts (ms)")
            arm.check_connection("CreateSession")
            self.open = True
            arm.sessions.append(
                (
                    self.router.transport.kind,
                    info.session_inactivity_timeout,
                    info.connection_inactivity_timeout,
                )
            )

        def CloseSession(self, options: Any = None) -> None:  # noqa: N802
            self.open = False

    class _Client:
        def __init__(self, router: RouterClient) -> None:
            self.router = router

        def _check(self, call: str) -> None:
            if self.router.transport.address is None:
                raise KortexError(f"{call}: the transport is not connected")
            arm.check_connection(call)

    class BaseClient(_Client):
        def SetServoingMode(self, info: Any) -> None:  # noqa: N802
            self._check("SetServoingMode")
            arm.set_servoing_mode(info)

        def SendTwistCommand(self, command: Any) -> None:  # noqa: N802
            self._check("SendTwistCommand")
            arm.send_twist(command)

        def Stop(self) -> None:  # noqa: N802
            self._check("Stop")
            arm.stop()

        def ApplyEmergencyStop(self) -> None:  # noqa: N802
            self._check("ApplyEmergencyStop")
            arm.apply_emergency_stop()

        def ClearFaults(self) -> None:  # noqa: N802
            self._check("ClearFaults")
            arm.clear_faults()

        def SendGripperCommand(self, command: Any) -> None:  # noqa: N802
            self._check("SendGripperCommand")
            arm.send_gripper(command)

        def GetMeasuredCartesianPose(self) -> Any:  # noqa: N802
            self._check("GetMeasuredCartesianPose")
            return arm.measured_pose()

    class BaseCyclicClient(_Client):
        def RefreshFeedback(self) -> Any:  # noqa: N802
            self._check("RefreshFeedback")
            return arm.refresh_feedback()

    return SimpleNamespace(
        Base_pb2=Base_pb2,
        BaseCyclic_pb2=BaseCyclic_pb2,
        Common_pb2=Common_pb2,
        Session_pb2=Session_pb2,
        TCPTransport=TCPTransport,
        UDPTransport=UDPTransport,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
    )
