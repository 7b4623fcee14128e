"""The experimenter's HTTP API: health, live state, trials, scene, e-stop, export, analysis,
mappings."""

from __future__ import annotations

import math
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import FileResponse, HTMLResponse, Response
from starlette.background import BackgroundTask

from backend.api.access import COOKIE_NAME, is_experimenter, policy_of, require_experimenter
from backend.api.schemas import (
    GamepadMapping,
    Health,
    InputChoice,
    Login,
    RowId,
    SceneReset,
    TrialCreate,
    TrialStarted,
    TrialStop,
)
from backend.control.realtime import normal_priority
from backend.control.service import ServiceError, TrialSpec
from backend.robots.base import RobotError
from backend.runtime import Runtime, ServerInputUnavailableError
from sim.tasks import EXPERIMENTAL_TASKS, TASK_NAMES, TRAINING_TASKS, goal_names


def get_runtime(request: Request) -> Runtime:
    """The running service (set up by the app's lifespan)."""
    runtime: Runtime | None = getattr(request.app.state, "runtime", None)
    if runtime is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the service is starting")
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]

#: The experimenter's routes (the secret is required when served on the network).
router = APIRouter(prefix="/api", dependencies=[Depends(require_experimenter)])
#: Routes anyone who reaches the service may call: health, and logging in.
public = APIRouter(prefix="/api")


def _conflict(exc: ServiceError | RobotError) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, str(exc))


@public.get("/health", response_model=Health)
def health(rt: RuntimeDep) -> Health:
    """Is the loop running, on which robot, and where is the 3D view."""
    svc = rt.service
    hz = svc.loop_hz
    return Health(
        status="ok" if svc.running else "degraded",
        robot=svc.robot.name,
        viser_port=rt.viser_port,
        viser_experimenter_port=rt.viser_experimenter_port,
        loop_hz=hz if math.isfinite(hz) else None,
        loop_running=svc.running,
        database=rt.database_label,
    )


@public.get("/access")
def access(request: Request) -> dict[str, bool]:
    """Does the panel need the experimenter's secret, and does this browser have it."""
    return {"login_required": policy_of(request).required, "logged_in": is_experimenter(request)}


@public.post("/login")
def login(body: Login, request: Request, response: Response) -> dict[str, bool]:
    """Check the experimenter's secret and keep it in an HttpOnly cookie for this browser."""
    policy = policy_of(request)
    if not policy.allows(body.secret):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "wrong secret")
    if policy.required:
        response.set_cookie(
            COOKIE_NAME,
            body.secret,
            httponly=True,
            samesite="strict",
            secure=request.url.scheme == "https",
        )
    return {"logged_in": True}


@public.post("/logout")
def logout(response: Response) -> dict[str, bool]:
    """Forget this browser's secret."""
    response.delete_cookie(COOKIE_NAME)
    return {"logged_in": False}


@router.get("/state")
def live_state(rt: RuntimeDep) -> dict[str, Any]:
    """The live state the panel shows (also pushed over the WebSocket)."""
    return rt.state()


@router.get("/loop-stats")
def loop_stats(rt: RuntimeDep) -> dict[str, Any]:
    """Loop timing over its newest minute, the writer's counters and the 3D view's frame times."""
    return {
        "loop": rt.service.loop_health(),
        "writer": rt.store.writer_stats(),
        "view": rt.view.stats() if rt.view is not None else None,
    }


@router.post("/loop-stats/reset")
def reset_loop_stats(rt: RuntimeDep) -> dict[str, bool]:
    """Start a new measurement window for the loop timing figures."""
    rt.service.reset_loop_health()
    return {"reset": True}


@router.get("/tasks")
def tasks() -> dict[str, Any]:
    """The tasks and their goal poses."""
    return {
        "tasks": [{"name": t, "goals": list(goal_names(t))} for t in TASK_NAMES],
        "experimental": list(EXPERIMENTAL_TASKS),
        "training": list(TRAINING_TASKS),
    }


@router.post("/trials", status_code=status.HTTP_201_CREATED, response_model=TrialStarted)
def start_trial(body: TrialCreate, rt: RuntimeDep) -> TrialStarted:
    """Reset the scene for the trial and start recording it."""
    try:
        spec = TrialSpec(body.task, body.goal, body.alpha_mode, body.alpha, body.show_alpha)
    except ServiceError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
    try:
        return TrialStarted(id=rt.service.start_trial(spec, override_dial=body.override_dial))
    except ServiceError as exc:
        raise _conflict(exc) from exc


@router.post("/trials/current/stop")
def stop_trial(rt: RuntimeDep, body: TrialStop | None = None) -> dict[str, Any]:
    """End the running trial (default status: aborted)."""
    try:
        trial_id = rt.service.stop_trial((body or TrialStop()).status)
    except ServiceError as exc:
        raise _conflict(exc) from exc
    return {"id": trial_id, "status": (body or TrialStop()).status}


@router.get("/trials")
def list_trials(
    rt: RuntimeDep, limit: Annotated[int, Query(ge=1, le=1000)] = 20
) -> list[dict[str, Any]]:
    """The most recent trials with their metrics, newest first."""
    return rt.study.mask_trials(rt.store.list_trials(limit))


@router.get("/trials/{trial_id}")
def get_trial(trial_id: RowId, rt: RuntimeDep) -> dict[str, Any]:
    """One trial with its metrics."""
    trial = rt.store.get_trial(trial_id)
    if trial is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no trial {trial_id}")
    return rt.study.mask_trials([trial])[0]


@router.post("/scene/reset")
def reset_scene(body: SceneReset, rt: RuntimeDep) -> dict[str, str]:
    """Put the object at the goal pose and the arm at the start pose."""
    try:
        TrialSpec(body.task, body.goal)
    except ServiceError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
    try:
        rt.service.reset_scene(body.task, body.goal)
    except ServiceError as exc:
        raise _conflict(exc) from exc
    return {"task": body.task, "goal": body.goal}


@router.post("/estop")
def estop(rt: RuntimeDep) -> dict[str, bool]:
    """Emergency stop: zero command from the next tick; a running trial is aborted."""
    rt.service.estop()
    return {"estop": True}


@router.post("/estop/release")
def release_estop(rt: RuntimeDep) -> dict[str, bool]:
    """Release the emergency stop."""
    rt.service.release_estop()
    return {"estop": False}


@router.post("/robot/clear-faults")
def clear_robot_faults(rt: RuntimeDep) -> dict[str, str | None]:
    """Clear the robot's faults (the experimenter's explicit action; logged as an event)."""
    try:
        cleared = rt.service.clear_robot_faults()
    except (ServiceError, RobotError) as exc:
        raise _conflict(exc) from exc
    return {"cleared": cleared}


@router.get("/export")
def export(rt: RuntimeDep) -> FileResponse:
    """Every table as CSV with its codebook, in one zip file.

    The export is written to a temporary folder and zipped on disk, then sent
    from the file, so memory stays flat whatever the size of the study. It is
    refused (409) while a session is in its blind perception test.
    """
    rt.study.refuse_while_blind("the export")  # a StudyError: 409 with what to do
    tmp = Path(tempfile.mkdtemp(prefix="soalab-export-"))
    try:
        csv_dir = tmp / "csv"
        csv_dir.mkdir()
        archive = tmp / "soalab-export.zip"
        with normal_priority():  # bulk work: below the 3D view and the browser
            rt.export(csv_dir)
            with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
                for path in sorted(csv_dir.iterdir()):
                    zf.write(path, path.name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FileResponse(
        archive,
        media_type="application/zip",
        filename="soalab-export.zip",
        background=BackgroundTask(shutil.rmtree, tmp, ignore_errors=True),
    )


@router.get("/analysis", response_class=HTMLResponse)
def analysis(rt: RuntimeDep) -> HTMLResponse:
    """The paper's analyses RQ1–RQ6 of the current database: ``report.html`` (self-contained).

    The study's trial-level files are exported (no samples) and analysed in a
    temporary folder, at normal priority. Refused (409) while a session is in
    its blind perception test, like the export: the report shows every alpha.
    """
    rt.study.refuse_while_blind("the analysis")  # a StudyError: 409 with what to do
    with tempfile.TemporaryDirectory(prefix="soalab-analysis-") as tmp:
        out = Path(tmp) / "report"
        with normal_priority():  # bulk work: below the 3D view and the browser
            rt.analyze(out)
        return HTMLResponse((out / "report.html").read_text(encoding="utf-8"))


@router.get("/gamepad-mappings")
def gamepad_mappings(rt: RuntimeDep) -> list[GamepadMapping]:
    """Every saved joystick mapping."""
    return rt.mappings.all()


@router.put("/input")
def choose_input(body: InputChoice, rt: RuntimeDep) -> dict[str, str]:
    """Read the participant's input from a page or from the server's devices (between trials)."""
    try:
        rt.set_input(body.input)
    except (ServiceError, ServerInputUnavailableError) as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return {"input": rt.input}


@router.get("/server-devices")
def server_devices(rt: RuntimeDep) -> list[dict[str, Any]]:
    """The stick and dial the service reads itself: axes by `ABS_*` code, buttons, live values.

    409 unless the service runs with `--input server`. A device's mapping is
    saved with `PUT /gamepad-mappings` (`gamepad_id` its `key`, `os`
    `linux-evdev`) and applies within a second.
    """
    if rt.server_devices is None:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            "the service reads a page's input: start it with --input server",
        )
    return rt.server_devices.live()


@router.put("/gamepad-mappings")
def save_gamepad_mapping(body: GamepadMapping, rt: RuntimeDep) -> GamepadMapping:
    """Save the mapping of one joystick (by `gamepad.id` and OS)."""
    rt.mappings.save(body)
    return body
