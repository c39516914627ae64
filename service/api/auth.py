"""Who may call what: ``Authorization: Bearer <key>`` checked for every request before it reaches a route, and
the same rule declared in the OpenAPI document.

A middleware rather than a route dependency: it answers before the body is read or parsed (an unauthenticated
client cannot make the service buffer an upload or learn about its validation), and it covers every path, a
route added later or a 404 included, without each router having to remember it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from fastapi import FastAPI
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.errors import error_response
from service.api.keys import KeyRing

Access = Literal["open", "api", "feed"]
API_SCHEME, FEED_SCHEME = "apiKey", "feedKey"
_SCHEMES = {
    API_SCHEME: "An ARAS_API_KEYS key: every endpoint but /livez and /readyz, when keys are set.",
    FEED_SCHEME: "An ARAS_FEED_KEYS key: publishing to the dashboard feed.",
}


@dataclass(frozen=True)
class AccessPolicy:
    open_paths: frozenset[str]
    """Paths anyone may call: health, and the dashboard's page (it holds no data and asks for the key itself)."""
    feed_route: tuple[str, str]
    """(method, path) of the feed's publishing, which takes a feed key."""

    def access(self, method: str, path: str) -> Access:
        if path in self.open_paths:
            return "open"
        return "feed" if (method.upper(), path) == self.feed_route else "api"


def _presented(scope: Scope) -> bytes | None:
    """The key of a ``Bearer`` Authorization header, None when there is none (or another scheme)."""
    header = dict(scope["headers"]).get(b"authorization")
    if header is None:
        return None
    scheme, _, key = header.strip().partition(b" ")
    if scheme.lower() != b"bearer":
        return None
    return key.strip() or None


class AuthMiddleware:
    """401 without a known key (with ``WWW-Authenticate: Bearer``), 403 for an API key on the feed's publishing.
    With no keys set at all the service is open (local development)."""

    def __init__(self, app: ASGIApp, policy: AccessPolicy, api_keys: KeyRing, feed_keys: KeyRing) -> None:
        self.app, self.policy, self.api_keys, self.feed_keys = app, policy, api_keys, feed_keys

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        refusal = self._refusal(scope) if scope["type"] in ("http", "websocket") else None
        if refusal is None:
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":  # none is served today; one added later is guarded all the same
            await send({"type": "websocket.close", "code": 1008})  # policy violation
            return
        status, code, message = refusal
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        await error_response(status, code, message, "authorization", headers)(scope, receive, send)

    def _refusal(self, scope: Scope) -> tuple[int, str, str] | None:
        access = self.policy.access(scope.get("method", "GET"), scope["path"])
        if access == "open" or not (self.api_keys or self.feed_keys):
            return None
        wanted = self.feed_keys if access == "feed" else self.api_keys
        if access == "api" and not wanted:
            return None  # only feed keys set: the rest stays open
        key = _presented(scope)
        if key is None:
            return 401, "unauthorized", "this endpoint needs a key: send the header Authorization: Bearer <key>"
        if wanted.matches(key):
            return None
        if access == "feed" and self.api_keys.matches(key):
            return 403, "forbidden", "publishing to the dashboard feed takes a key of ARAS_FEED_KEYS, not an API key"
        setting = "ARAS_FEED_KEYS" if access == "feed" else "ARAS_API_KEYS"
        return 401, "invalid_key", f"the key sent in the Authorization header is not one of {setting}"


def declare_security(schema: dict[str, Any], policy: AccessPolicy) -> None:
    """Add the bearer schemes to ``schema`` and, on every operation the policy protects, its scheme and the 401
    (403 for the feed) answers with the error body. In place, so FastAPI's cached document carries them."""
    components = schema.setdefault("components", {})
    components.setdefault("securitySchemes", {}).update(
        {name: {"type": "http", "scheme": "bearer", "description": text} for name, text in _SCHEMES.items()}
    )
    error = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    for path, operations in schema.get("paths", {}).items():
        for method, operation in operations.items():
            access = policy.access(method, path)
            if access == "open":
                continue
            operation["security"] = [{FEED_SCHEME if access == "feed" else API_SCHEME: []}]
            responses = operation.setdefault("responses", {})
            responses["401"] = {"description": "No key, or not a known one.", "content": error}
            if access == "feed":
                responses["403"] = {"description": "An API key, which may not publish.", "content": error}


def install_openapi_security(app: FastAPI, policy: AccessPolicy) -> None:
    """``app.openapi()`` with ``declare_security`` applied, once, to the document FastAPI builds and caches."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            declare_security(build(), policy)  # build() caches its document in app.openapi_schema
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]
