"""The one place that maps errors to HTTP status codes and JSON bodies ``{"error": ..., "detail": ...}``."""

from __future__ import annotations

import json
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from calibrators import CalibratorFormatError
from detector.errors import DataFormatError

from .body_limit import BodyTooLarge
from .store import StoreUnwritable, VersionNotFound

log = logging.getLogger("calidet.service")


class ErrorItem(BaseModel):
    loc: list[str] = Field(description="where in the request")
    msg: str


class ErrorBody(BaseModel):
    """Every 4xx / 5xx body: a stable machine-readable code and a human-readable explanation."""

    error: str = Field(description="machine-readable code, e.g. invalid_point_cloud, body_too_large")
    detail: str | list[ErrorItem] = Field(description="what is wrong (a list of fields for invalid_request)")


_ERRORS = {
    400: "bad request (unknown format, malformed multipart, bad query value)",
    401: "missing or wrong admin token",
    403: "admin endpoints are disabled (no token configured)",
    404: "no such calibration version",
    409: "a stored calibrator is corrupt or fitted for another model; or the refit is not better",
    413: "body, frame count or point count over the limit",
    415: "unsupported content type",
    422: "the request parses but its content is invalid (point cloud, labels, parameters)",
    500: "an unexpected server error (logged); the body says no more",
    503: "over the concurrency limit or not ready (retry after Retry-After seconds); or the calibration "
    "store cannot be written now (state_unwritable: detection still works)",
}
ERROR_RESPONSES: dict[int | str, dict] = {
    code: {"model": ErrorBody, "description": text} for code, text in _ERRORS.items()
}


class APIError(Exception):
    def __init__(self, status: int, error: str, detail: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status, self.error, self.detail, self.headers = status, error, detail, headers or {}


def bad_request(detail: str) -> APIError:
    return APIError(400, "bad_request", detail)


def _json(status: int, error: str, detail, headers=None) -> JSONResponse:
    return JSONResponse({"error": error, "detail": detail}, status_code=status, headers=headers)


class RefuseWebSocket:
    """ASGI middleware: no route speaks WebSocket, so a WebSocket handshake is refused with the service's
    JSON error (400 ``websocket_not_served``, through the ASGI WebSocket denial response where the server
    offers it) instead of a bare 403 with an empty body."""

    def __init__(self, app) -> None:  # noqa: ANN001 - any ASGI app
        self.app = app

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001 - ASGI
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        if "websocket.http.response" not in scope.get("extensions", {}):
            await send({"type": "websocket.close", "code": 1008})
            return
        body = json.dumps(
            {
                "error": "websocket_not_served",
                "detail": "calidet serves HTTP only: send the request without Upgrade",
            }
        ).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        await send({"type": "websocket.http.response.start", "status": 400, "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(APIError)
    async def _api(_: Request, exc: APIError):
        return _json(exc.status, exc.error, exc.detail, exc.headers)

    @app.exception_handler(BodyTooLarge)
    async def _too_large(_: Request, exc: BodyTooLarge):
        return _json(413, "body_too_large", str(exc))

    @app.exception_handler(DataFormatError)
    async def _data(_: Request, exc: DataFormatError):
        return _json(422, "invalid_point_cloud", str(exc))

    @app.exception_handler(CalibratorFormatError)
    async def _cal(_: Request, exc: CalibratorFormatError):
        return _json(409, "invalid_calibrator", str(exc))

    @app.exception_handler(VersionNotFound)
    async def _missing(_: Request, exc: VersionNotFound):
        return _json(404, "not_found", str(exc))

    @app.exception_handler(StoreUnwritable)
    async def _unwritable(_: Request, exc: StoreUnwritable):
        return _json(503, "state_unwritable", str(exc), {"Retry-After": "30"})

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.error("unhandled %s on %s %s", type(exc).__name__, request.method, request.url.path)
        return _json(500, "internal_error", f"unexpected server error ({type(exc).__name__}); see the logs")

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        errs = [
            {"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", ""))} for e in exc.errors()
        ]
        return _json(422, "invalid_request", errs)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        return _json(exc.status_code, "http_error", str(exc.detail), getattr(exc, "headers", None))
