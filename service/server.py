"""Running the app: ``aras serve`` under uvicorn, and ``aras openapi`` to regenerate the checked-in spec."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from service.app import create_app
from service.logs import configure_logging
from service.runtime import tune_allocator
from service.settings import Settings


def serve(host: str | None = None, port: int | None = None) -> int:
    import uvicorn

    overrides = {key: value for key, value in (("host", host), ("port", port)) if value is not None}
    settings = Settings(**overrides)
    configure_logging(settings.log_level)
    tune_allocator()
    # Our middleware writes the access log as JSON with the request id; uvicorn's own would repeat it.
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        log_level=settings.log_level,
    )
    return 0


def openapi_document() -> dict[str, object]:
    return create_app(Settings()).openapi()


def write_openapi(out: str) -> int:
    text = json.dumps(openapi_document(), indent=2, ensure_ascii=False) + "\n"
    if out == "-":
        sys.stdout.write(text)
    else:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text, encoding="utf-8")
    return 0
