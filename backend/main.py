"""The FastAPI application: ``create_app(settings)``; all wiring happens in the lifespan."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from backend.api import routes, ws
from backend.config import Settings
from backend.runtime import Runtime

FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"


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
    app.include_router(routes.router)
    app.include_router(ws.router)
    app.mount("/static", StaticFiles(directory=FRONTEND_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def panel() -> RedirectResponse:
        return RedirectResponse("/static/index.html")

    return app
