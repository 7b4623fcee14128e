"""The Gen3 driver connected to an emulated arm: ``--robot gen3-emulator``."""

from __future__ import annotations

from backend.robots.gen3 import Gen3Config, Gen3Robot
from backend.robots.kortex_emulator.arm import EmulatedArm, EmulatorConfig
from backend.robots.kortex_emulator.clients import kortex_api


class EmulatedGen3(Gen3Robot):
    """``Gen3Robot``, unchanged, talking to an ``EmulatedArm`` it starts and stops.

    ``arm`` is the emulated arm (the lab's side: faults, a cut cable, the scene).
    """

    def __init__(
        self, config: Gen3Config | None = None, emulator: EmulatorConfig | None = None
    ) -> None:
        self.arm = EmulatedArm(emulator)
        super().__init__(
            config,
            api=lambda: kortex_api(self.arm),
            scene_setup=self.arm.reset_scene,
            name="gen3-emulator",
        )

    def _connect(self) -> None:
        self.arm.start()
        try:
            super()._connect()
        except BaseException:
            self.arm.close()
            raise

    def _disconnect(self) -> None:
        try:
            super()._disconnect()
        finally:
            self.arm.close()
