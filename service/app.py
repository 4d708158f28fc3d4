"""The app factory. ``create_app()`` builds the FastAPI app; its lifespan loads the bundle once per worker."""

from __future__ import annotations

import contextlib
import logging
import os
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from starlette.concurrency import run_in_threadpool

from .allocator import keep_freed_memory
from .body_limit import BodyLimitMiddleware
from .errors import ERROR_RESPONSES, RefuseWebSocket, install_error_handlers
from .metrics import ServiceMetrics
from .observe import ObserveMiddleware
from .routes import calibration, detect, health, ui, v2
from .settings import STARTED_DIR_ENV, Settings
from .state import AppState

log = logging.getLogger("calidet.service")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = ServiceMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        keep_freed_memory()  # this worker process's allocator: each request's body reuses freed pages
        app.state.calidet = await run_in_threadpool(AppState.load, settings, metrics)
        if started := os.environ.get(STARTED_DIR_ENV):  # calidet serve: this worker is up
            with contextlib.suppress(OSError):
                (Path(started) / str(os.getpid())).touch()
        log.info(
            "loaded bundle %s (%s), calibration version %d",
            settings.bundle,
            app.state.calidet.bundle.onnx_sha256[:12],
            app.state.calidet.store.active().version,
        )
        yield
        app.state.calidet = None

    app = FastAPIOffline(  # Swagger UI and ReDoc served from the package: /docs works offline
        title="calidet",
        version="0.1.0",
        description="Calibrated LiDAR car detections (PIXOR with variance heads, Feng et al. 2019): scores that "
        "mean what they say, boxes with variances and confidence intervals, online recalibration.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.calidet = None
    install_error_handlers(app)
    app.include_router(health.router, responses=ERROR_RESPONSES)
    app.include_router(detect.router, responses=ERROR_RESPONSES)
    app.include_router(calibration.router, responses=ERROR_RESPONSES)
    app.include_router(v2.router)
    app.include_router(ui.router)

    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=settings.max_body_bytes,
        timeout_s=settings.body_timeout_s,
        min_rate=settings.body_min_rate_bytes,
    )
    app.add_middleware(ObserveMiddleware, metrics=metrics)  # outermost: it sees the body guard's 413 / 408
    app.add_middleware(RefuseWebSocket)  # a WebSocket handshake: JSON 400 (Observe counts HTTP only)
    return app


def app_from_env() -> FastAPI:
    """The uvicorn factory target: ``uvicorn --factory service.app:app_from_env``."""
    return create_app(Settings())
