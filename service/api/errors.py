"""One error body for every 4xx/5xx: ``{"error": {"code", "message", "field"}}``, and the handlers that make it.

The catch-all 500 is ObservabilityMiddleware's (service/api/middleware.py): there it carries the request id and
leaves a keep-alive connection open."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.cache.stores import StoreUnavailable
from service.core.errors import InputError
from service.imaging import ImageError
from service.pool import BackendError, DeadlineExceeded, Overloaded, WorkerUnavailable

log = logging.getLogger(__name__)


class ErrorDetail(BaseModel):
    model_config = ConfigDict(extra="forbid")

    code: str
    message: str
    field: str | None = None


class ErrorBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    error: ErrorDetail


class ApiError(Exception):
    """An error the service answers with deliberately: status, machine code, a message a person can act on."""

    def __init__(
        self, status: int, code: str, message: str, field: str | None = None, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.field = status, code, message, field
        self.headers = headers or {}


_DESCRIPTIONS = {
    400: "The request is malformed: not an image, a truncated image, a zero-size image, bad depth.",
    404: "No such route or resource (a risk map may have expired).",
    413: "The body or the image is too large.",
    415: "Unsupported content type or image format.",
    422: "A field is missing, of the wrong type, out of range, or not finite.",
    429: "Every worker queue is full; retry after the Retry-After header's seconds.",
    503: "Not ready: no worker alive, a worker died mid-request, a backend or the cache is unavailable.",
    504: "The request passed its deadline inside the service.",
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries declaring the error body for these statuses."""
    return {status: {"model": ErrorBody, "description": _DESCRIPTIONS[status]} for status in statuses}


COMMON_ERRORS = (413, 415, 422, 429, 503, 504)


def error_response(
    status: int, code: str, message: str, field: str | None, headers: dict[str, str] | None = None
) -> JSONResponse:
    content = ErrorBody(error=ErrorDetail(code=code, message=message, field=field)).model_dump()
    return JSONResponse(status_code=status, content=content, headers=headers)


def _validation_field(location: tuple[Any, ...]) -> str | None:
    parts = [str(part) for part in location if part not in ("body", "query", "path", "header", "form")]
    return ".".join(parts) or None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_: Request, error: ApiError) -> JSONResponse:
        return error_response(error.status, error.code, error.message, error.field, error.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, error: RequestValidationError) -> JSONResponse:
        first = error.errors()[0] if error.errors() else {"loc": (), "msg": "invalid request", "type": "invalid"}
        # A body that is not JSON at all has no field; its location is only a character offset.
        field = None if first.get("type") == "json_invalid" else _validation_field(tuple(first.get("loc", ())))
        message = f"{field}: {first.get('msg')}" if field else str(first.get("msg"))
        return error_response(422, str(first.get("type", "invalid")), message, field)

    @app.exception_handler(InputError)
    async def input_error(_: Request, error: InputError) -> JSONResponse:
        return error_response(422, "invalid_value", str(error), error.field)

    @app.exception_handler(ImageError)
    async def image_error(_: Request, error: ImageError) -> JSONResponse:
        return error_response(error.status, error.code, error.message, error.field)

    @app.exception_handler(Overloaded)
    async def overloaded(_: Request, error: Overloaded) -> JSONResponse:
        return error_response(429, "overloaded", str(error), None, {"Retry-After": str(error.retry_after_s)})

    @app.exception_handler(DeadlineExceeded)
    async def deadline(_: Request, error: DeadlineExceeded) -> JSONResponse:
        return error_response(504, "deadline_exceeded", str(error), None)

    @app.exception_handler(WorkerUnavailable)
    async def unavailable(_: Request, error: WorkerUnavailable) -> JSONResponse:
        return error_response(503, "worker_unavailable", str(error), None, {"Retry-After": "1"})

    @app.exception_handler(BackendError)
    async def backend(_: Request, error: BackendError) -> JSONResponse:
        log.error("backend failed: %s", error, exc_info=error.__cause__)
        return error_response(503, "backend_error", str(error), None, {"Retry-After": "1"})

    @app.exception_handler(StoreUnavailable)
    async def store(_: Request, error: StoreUnavailable) -> JSONResponse:
        return error_response(503, "cache_unavailable", str(error), None, {"Retry-After": "1"})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, error: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(error.status_code, "http_error")
        return error_response(error.status_code, code, str(error.detail), None, getattr(error, "headers", None))
