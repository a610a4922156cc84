"""One error format for every failure: ``{"error": {"code": ..., "message": ..., "details": [...]}}``.

Handlers turn validation errors, HTTP errors, database outages (503) and storage
failures into that shape; an unexpected exception becomes a 500 with an incident id
that is in the server log, never a stack trace in the response.
"""

from __future__ import annotations

import logging
import secrets
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, JsonValue
from sqlalchemy.exc import DataError, DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from store.blobs import BlobError, BlobHashMismatch, BlobStoreFull, BlobTooLarge
from store.errors import Conflict, Invalid, NotFound, StoreError

log = logging.getLogger("paintlab.server")

CODES: dict[int, str] = {
    400: "bad_request",
    401: "unauthenticated",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    408: "request_timeout",
    409: "conflict",
    411: "length_required",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "too_many_requests",
    500: "internal_error",
    503: "unavailable",
    507: "storage_full",
}


class ErrorDetail(BaseModel):
    code: str = Field(description="stable, machine-readable: not_found, forbidden, validation_error, ...")
    message: str = Field(description="what went wrong and, where it can, what to do about it")
    details: list[dict[str, JsonValue]] | None = Field(default=None, description="per-field problems")


class ErrorResponse(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"error": {"code": "not_found", "message": "no material with id 42"}},
    ]})

    error: ErrorDetail


def error_responses(*statuses: int) -> dict[int | str, dict[str, object]]:
    """``responses=`` for a route: the error schema documented for each status."""
    return {status: {"model": ErrorResponse, "description": HTTPStatus(status).phrase} for status in statuses}


class ApiError(Exception):
    """An expected failure with its HTTP status, code and a message for the user."""

    def __init__(self, status: int, message: str, *, code: str | None = None,
                 details: list[dict[str, JsonValue]] | None = None, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = status
        self.code = code or CODES.get(status, "error")
        self.message = message
        self.details = details
        self.headers = headers


def error_json(status: int, code: str, message: str, *, details: list[dict[str, JsonValue]] | None = None,
               headers: dict[str, str] | None = None) -> JSONResponse:
    body = ErrorResponse(error=ErrorDetail(code=code, message=message, details=details))
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status, headers=headers)


async def _api_error(request: Request, error: ApiError) -> JSONResponse:
    return error_json(error.status, error.code, error.message, details=error.details, headers=error.headers)


# The store's refusals (store/errors.py) as the statuses the API documents for them.
STORE_STATUS: dict[type[StoreError], int] = {NotFound: 404, Invalid: 422, Conflict: 409}


async def _store_error(request: Request, error: StoreError) -> JSONResponse:
    status = next((code for kind, code in STORE_STATUS.items() if isinstance(error, kind)), 400)
    return error_json(status, CODES[status], str(error))


async def _http_error(request: Request, error: StarletteHTTPException) -> JSONResponse:
    if error.status_code == 404 and error.detail == "Not Found":
        message = f"no route {request.method} {request.url.path}; the API is under /api/v1 (see /openapi.json)"
    elif error.status_code == 405:
        message = f"{request.method} is not allowed on {request.url.path}"
    else:
        message = str(error.detail)
    return error_json(error.status_code, CODES.get(error.status_code, "error"), message,
                      headers=getattr(error, "headers", None))


def _location(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(part) for part in loc)


async def _validation_error(request: Request, error: RequestValidationError) -> JSONResponse:
    details: list[dict[str, JsonValue]] = []
    for item in error.errors():
        details.append({"field": _location(tuple(item.get("loc", ()))), "message": item.get("msg", ""),
                        "type": item.get("type", "")})
    summary = "; ".join(f"{d['field']}: {d['message']}" for d in details[:5])
    more = f" (and {len(details) - 5} more)" if len(details) > 5 else ""
    return error_json(422, "validation_error", f"invalid request: {summary}{more}", details=details)


async def _data_error(request: Request, error: DataError) -> JSONResponse:
    """A value the database refused (out of range, too long, a NUL character): the client's to fix."""
    reason = (str(getattr(error, "orig", None) or "").strip().splitlines() or ["value out of range"])[0]
    return error_json(422, "validation_error", f"the database refused a value: {reason[:200]}")


async def _database_error(request: Request, error: Exception) -> JSONResponse:
    if isinstance(error, DBAPIError) and not isinstance(error, OperationalError | InterfaceError) \
            and not error.connection_invalidated:
        return await _unexpected(request, error)
    reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or [type(error).__name__])[0]
    log.warning("database unavailable during %s %s: %s", request.method, request.url.path, reason)
    return error_json(503, "database_unavailable", "the database is unreachable or overloaded; nothing was changed "
                      "by this request, try again shortly", headers={"Retry-After": "5"})


async def _blob_error(request: Request, error: BlobError) -> JSONResponse:
    if isinstance(error, BlobStoreFull):
        return error_json(507, "storage_full", str(error))
    if isinstance(error, BlobTooLarge):
        return error_json(413, "payload_too_large", str(error))
    if isinstance(error, BlobHashMismatch):
        return error_json(422, "hash_mismatch", str(error))
    log.error("blob store failure during %s %s: %s", request.method, request.url.path, error)
    return error_json(503, "storage_unavailable", f"the blob store failed; nothing was stored ({error})")


async def _unexpected(request: Request, error: Exception) -> JSONResponse:
    return _incident(request.method, request.url.path, error)


def _incident(method: str, path: str, error: BaseException) -> JSONResponse:
    incident = secrets.token_hex(6)
    log.error("incident %s: unhandled error in %s %s", incident, method, path, exc_info=error)
    return error_json(500, "internal_error", f"internal server error (incident {incident} is in the server log)")


class Incidents:
    """Pure ASGI middleware, just inside Starlette's own error middleware: an unexpected error is
    logged once (one line with its incident id, and its traceback), answered with the API's 500,
    and not raised on (Starlette's middleware and uvicorn would each log the traceback again). A
    client that went away mid-request is one INFO line, not a 500.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_tracking(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_tracking)
        except ClientDisconnect:
            log.info("%s %s: the client disconnected before the request ended", scope["method"], scope["path"])
        except Exception as error:  # the last line of defence: everything else has its own handler
            response = _incident(scope["method"], scope["path"], error)
            if not started:
                await response(scope, receive, send)


def install_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(StoreError, _store_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    for kind in (OperationalError, InterfaceError, PoolTimeoutError, DBAPIError):
        app.add_exception_handler(kind, _database_error)
    app.add_exception_handler(DataError, _data_error)  # type: ignore[arg-type]
    app.add_exception_handler(BlobError, _blob_error)  # type: ignore[arg-type]
    app.add_exception_handler(Exception, _unexpected)
