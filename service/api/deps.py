"""Dependencies the routers share, as Annotated aliases."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.api.errors import ApiError
from service.serving.context import Deadline, Services


# Every dependency is async: FastAPI runs plain functions in a thread pool, a thread hop per request.
async def get_services(request: Request) -> Services:
    return request.app.state.services


async def get_deadline(request: Request) -> Deadline:
    return Deadline(request.app.state.services.settings.request_timeout_s)


def require_content_type(*accepted: str):
    """415 unless the request's Content-Type is one of ``accepted``."""

    async def check(request: Request) -> None:
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type not in accepted:
            raise ApiError(
                415,
                "unsupported_media_type",
                f"Content-Type must be {' or '.join(accepted)}, got {content_type or 'none'}",
                "content-type",
            )

    return Depends(check)


async def check_form_fields(request: Request, allowed: frozenset[str]) -> None:
    """Unknown fields are refused (a typo must not pass silently), and so are empty ones: FastAPI would read an
    empty optional field as absent."""
    form = await request.form()
    unknown = sorted(set(form.keys()) - allowed)
    if unknown:
        raise ApiError(
            422, "extra_forbidden", f"unknown form field {unknown[0]!r}; allowed: {sorted(allowed)}", unknown[0]
        )
    for name, value in form.multi_items():
        if isinstance(value, str) and value == "":
            raise ApiError(422, "empty_field", f"{name}: must not be empty (leave the field out instead)", name)


ServicesDep = Annotated[Services, Depends(get_services)]
DeadlineDep = Annotated[Deadline, Depends(get_deadline)]
