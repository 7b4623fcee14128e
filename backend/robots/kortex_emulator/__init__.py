"""A Kortex emulator: the Gen3's API as the driver sees it, backed by the MuJoCo twin.

``kortex_api(arm)`` is a stand-in for the ``kortex_api`` package: the same names
(transports, router, session manager, ``BaseClient``, ``BaseCyclicClient``, the
message modules), so the Gen3 driver runs unchanged against an ``EmulatedArm``.
"""

from backend.robots.kortex_emulator.arm import EmulatedArm, EmulatorConfig, KortexError
from backend.robots.kortex_emulator.clients import kortex_api

__all__ = ["EmulatedArm", "EmulatorConfig", "KortexError", "kortex_api"]
