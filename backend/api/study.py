"""The study's HTTP API: participants, sessions and their runner, tablet pairing, the tablet.

Experimenter routes (``/api/participants``, ``/api/sessions``) need the
experimenter's secret when served on the network; the tablet's routes
(``/api/tablet/{session_id}/...``) take that session's tablet token as a
bearer token and answer nothing else. Refusals carry a message that says why:
404 unknown, 409 not possible now (an illegal transition, a stale request),
422 malformed, 401/403 a missing or foreign tablet token (``study_error_handler``,
registered by the app, turns every ``StudyError`` into its status and message).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import segno
from fastapi import APIRouter, Depends, Header, Request, status
from fastapi.responses import JSONResponse

from backend.api.access import bearer, require_experimenter
from backend.api.routes import RuntimeDep
from backend.api.schemas import (
    ParticipantCreate,
    RowId,
    SessionAction,
    SessionCreate,
    TabletAnswers,
)
from backend.config import is_loopback
from backend.study.plan import PlanOptions
from backend.study.service import StudyError
from backend.vocabulary import AlphaCap

router = APIRouter(prefix="/api", dependencies=[Depends(require_experimenter)])
tablet = APIRouter(prefix="/api/tablet")


async def study_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """A study refusal as HTTP: its status (404, 409, 422, 401, 403) and its message."""
    assert isinstance(exc, StudyError)
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
    return JSONResponse({"detail": str(exc)}, status_code=exc.status, headers=headers)


@router.post("/participants", status_code=status.HTTP_201_CREATED)
def enrol(body: ParticipantCreate, rt: RuntimeDep) -> dict[str, Any]:
    """Enrol a participant; the plan is drawn from the seed and stored now."""
    capped = body.agency_cap_theta_max_deg is not None
    options = None
    if capped or body.goal_inference:
        options = PlanOptions(
            preference_alpha_cap=AlphaCap.AGENCY_CAP if capped else AlphaCap.NONE,
            preference_theta_max_rad=(
                math.radians(body.agency_cap_theta_max_deg)
                if body.agency_cap_theta_max_deg is not None
                else None
            ),
            preference_goal_inference=body.goal_inference,
        )
    return rt.study.enrol(body.code, body.seed, body.notes, options)


@router.get("/participants")
def participants(rt: RuntimeDep) -> list[dict[str, Any]]:
    """Every participant, newest first, with their sessions."""
    return rt.study.participants()


@router.get("/participants/{participant_id}")
def participant(participant_id: RowId, rt: RuntimeDep) -> dict[str, Any]:
    """One participant."""
    return rt.study.participant(participant_id)


@router.get("/participants/{participant_id}/plan")
def participant_plan(participant_id: RowId, rt: RuntimeDep) -> dict[str, Any]:
    """A participant's whole stored plan, alphas included (for the protocol's records)."""
    return rt.study.plan(participant_id).to_json_dict()


@router.post("/sessions", status_code=status.HTTP_201_CREATED)
def start_session(body: SessionCreate, rt: RuntimeDep) -> dict[str, Any]:
    """Open a session at the first step of the participant's plan."""
    return rt.study.start_session(body.participant_id)


@router.get("/sessions")
def sessions(rt: RuntimeDep) -> list[dict[str, Any]]:
    """Every session, in short."""
    return rt.study.sessions()


@router.get("/sessions/{session_id}")
def session(session_id: RowId, rt: RuntimeDep) -> dict[str, Any]:
    """The session as the panel shows it: the step, what to do now, the tablet, the log."""
    return rt.study.view(session_id)


@router.post("/sessions/{session_id}/actions")
def act(session_id: RowId, body: SessionAction, rt: RuntimeDep) -> dict[str, Any]:
    """Apply one of the runner's actions; 409 with the reason when it is not possible now."""
    return rt.study.act(
        session_id,
        body.action,
        reason=body.reason,
        success=body.success,
        revision=body.revision,
        override_dial=body.override_dial,
    )


@router.post("/sessions/{session_id}/tablet")
def pair_tablet(session_id: RowId, request: Request, rt: RuntimeDep) -> dict[str, Any]:
    """A new tablet token for the session, as a URL and its QR code (SVG)."""
    base = rt.settings.public_url or str(request.base_url)
    pairing = rt.study.pair_tablet(session_id, base)
    qr = segno.make(pairing.url, error="m")
    warning = None
    if rt.settings.public_url is None and is_loopback(request.url.hostname or ""):
        warning = (
            "the panel was opened at a loopback address, which a tablet cannot reach: "
            "serve with --host 0.0.0.0 (or set SOALAB_PUBLIC_URL) and open the panel at "
            "this machine's network address"
        )
    return {
        "session_id": pairing.session_id,
        "url": pairing.url,
        "qr_svg": qr.svg_inline(scale=5, border=2),
        "warning": warning,
    }


TokenHeader = Annotated[str | None, Header(alias="authorization")]


@tablet.get("/{session_id}/screen")
def tablet_screen(session_id: RowId, rt: RuntimeDep, authorization: TokenHeader = None) -> Any:
    """What the tablet shows now: one question set, or a neutral waiting screen."""
    return rt.study.tablet_screen(session_id, bearer(authorization))


@tablet.post("/{session_id}/answers")
def tablet_answers(
    session_id: RowId, body: TabletAnswers, rt: RuntimeDep, authorization: TokenHeader = None
) -> dict[str, Any]:
    """Store one screen's answers; answered only once they are committed."""
    return rt.study.submit_answers(
        session_id,
        bearer(authorization),
        body.screen_key,
        body.instrument_hash,
        body.answers,
    )
