"""The FastAPI application: ``create_app(settings)``; all wiring happens in the lifespan."""

from __future__ import annotations

import logging
import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from backend.api import routes, study, views, ws
from backend.api.access import AccessPolicy, ExperimenterGate, LoopbackGuard
from backend.api.limits import BodyLimit, validation_error_handler
from backend.config import Settings
from backend.runtime import Runtime
from backend.study.service import StudyError

FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"

log = logging.getLogger(__name__)


def access_policy(settings: Settings) -> AccessPolicy:
    """The configured secret, honoured on loopback too; else no login on loopback, and
    elsewhere a new secret printed now."""
    if settings.experimenter_secret is not None:
        if settings.loopback_only:
            log.warning(
                "served on %s with SOALAB_EXPERIMENTER_SECRET set: the panel asks for it "
                "(unset it for no login on this computer)",
                settings.host,
            )
        return AccessPolicy(settings.experimenter_secret.get_secret_value(), required=True)
    if settings.loopback_only:
        return AccessPolicy(None, required=False)
    secret = secrets.token_urlsafe(12)
    log.warning(
        "served on %s: the panel asks for the experimenter's secret, generated for this "
        "run: %s (set SOALAB_EXPERIMENTER_SECRET to choose one)",
        settings.host,
        secret,
    )
    return AccessPolicy(secret, required=True)


def socket_options(settings: Settings) -> dict[str, Any]:
    """The WebSocket options of the HTTP server the service runs in (uvicorn's keywords).

    The largest frame: the input socket checks its own, smaller cap, the 3D views' relay
    theirs. No permessage-deflate: the views' messages are already zstd-compressed by
    viser, and deflating megabytes of meshes again would run on the event loop that
    receives the joystick.
    """
    return {
        "ws_max_size": max(settings.ws_max_message_bytes, views.VIEW_MAX_MESSAGE_BYTES),
        "ws_per_message_deflate": False,
    }


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service as an ASGI app; it starts the loop, database and views on startup."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime = Runtime(settings).start()
        app.state.runtime = runtime
        try:
            yield
        finally:
            app.state.runtime = None
            runtime.stop()

    app = FastAPI(title="SoA Lab", version="0.1.0", lifespan=lifespan)
    app.state.runtime = None
    app.state.settings = settings
    app.state.access = access_policy(settings)
    # The participant display's link carries this; a new one at each start.
    app.state.display_token = secrets.token_urlsafe(16)
    app.include_router(routes.public)
    app.include_router(routes.router)
    app.include_router(study.router)
    app.include_router(study.tablet)
    app.add_exception_handler(StudyError, study.study_error_handler)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    # Outermost first at the door: the loopback guard, the secret, then the body's size.
    app.add_middleware(BodyLimit, max_bytes=settings.max_request_body_bytes)
    app.add_middleware(ExperimenterGate, policy=app.state.access)
    if settings.loopback_only:
        app.add_middleware(LoopbackGuard, port=settings.port)
    app.include_router(ws.router)
    app.include_router(views.router)
    app.include_router(views.api)
    app.mount("/static", StaticFiles(directory=FRONTEND_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def panel() -> RedirectResponse:
        return RedirectResponse("/static/index.html")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:
        # Pages that name no icon (the analysis report, the API's own pages) get the
        # panel's, where a browser looks for one: no 404 on each load.
        return FileResponse(FRONTEND_DIR / "favicon.svg", media_type="image/svg+xml")

    @app.get("/tablet/{session_id}", include_in_schema=False)
    def tablet_page(session_id: int) -> FileResponse:
        return FileResponse(FRONTEND_DIR / "tablet.html", headers={"Cache-Control": "no-store"})

    return app
