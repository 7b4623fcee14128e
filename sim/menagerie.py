"""Loading the robot models (Kinova Gen3, Robotiq 2F-85) through ``mujoco-menagerie``.

``mujoco-menagerie`` downloads each model the first time it is asked for, or reads
it from the folder named by the environment variable ``MENAGERIE_ROOT`` (laid out
like a checkout of MuJoCo Menagerie). When neither works we raise
:class:`sim.errors.ModelUnavailableError` with one message that says what to do.
"""

from __future__ import annotations

import logging
import os

import mujoco
import mujoco_menagerie as mm

from sim.errors import ModelUnavailableError

_log = logging.getLogger(__name__)

#: (Menagerie robot name, entry point) of the arm and of the gripper.
ARM_MODEL = ("kinova_gen3", "gen3")
GRIPPER_MODEL = ("robotiq_2f85", "2f85")


def _fix_hint() -> str:
    root = os.environ.get("MENAGERIE_ROOT")
    where = f"MENAGERIE_ROOT is set to {root!r}" if root else "MENAGERIE_ROOT is not set"
    return (
        f"{where}. Set the environment variable MENAGERIE_ROOT to a folder laid out like a "
        "MuJoCo Menagerie checkout that contains kinova_gen3/ (gen3.xml) and robotiq_2f85/ "
        "(2f85.xml), or unset it and allow mujoco-menagerie to download the models "
        "(needs internet access)."
    )


def load_spec(robot: str, entry: str) -> mujoco.MjSpec:
    """Parse one Menagerie entry point (e.g. ``("kinova_gen3", "gen3")``) into a fresh MjSpec.

    Raises :class:`ModelUnavailableError` when the model can be neither downloaded nor
    read from ``MENAGERIE_ROOT``.
    """
    try:
        model = mm.get(robot)
        model.files(entry)  # every file the entry point needs exists (cheap, no MuJoCo)
        spec = model.spec(entry)
    except (mm.MenagerieError, OSError, ValueError) as exc:
        # MenagerieError: not under MENAGERIE_ROOT, download failed, ...;
        # OSError / ValueError: files missing or unreadable when MuJoCo parses them.
        raise ModelUnavailableError(
            f"cannot load the Menagerie model {robot}/{entry} ({exc}). {_fix_hint()}"
        ) from exc
    _log.debug("loaded Menagerie model %s/%s", robot, entry)
    return spec


def load_arm_spec() -> mujoco.MjSpec:
    """The Kinova Gen3 (7 DOF, position actuators) as a fresh MjSpec."""
    return load_spec(*ARM_MODEL)


def load_gripper_spec() -> mujoco.MjSpec:
    """The Robotiq 2F-85 as a fresh MjSpec."""
    return load_spec(*GRIPPER_MODEL)
