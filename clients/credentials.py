"""The keys a client sends: ``--api-key`` / ``ARAS_API_KEY`` on every call, ``--feed-key`` / ``ARAS_FEED_KEY``
to publish to the dashboard feed. A service that a client starts for itself gets keys generated for the run."""

from __future__ import annotations

import argparse
import os
import secrets
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Credentials:
    api_key: str | None = field(default=None, repr=False)  # repr=False: a traceback or log must not show it
    feed_key: str | None = field(default=None, repr=False)

    def headers(self) -> dict[str, str]:
        """The headers of a call with the API key (none without one)."""
        return _bearer(self.api_key)

    def feed_headers(self) -> dict[str, str]:
        """The headers of a post to the dashboard feed."""
        return _bearer(self.feed_key)

    def service_env(self) -> dict[str, str]:
        """The ARAS_* settings of a service that takes these keys."""
        keys = {"ARAS_API_KEYS": self.api_key, "ARAS_FEED_KEYS": self.feed_key}
        return {name: key for name, key in keys.items() if key}


def _bearer(key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"} if key else {}


def add_arguments(parser: argparse.ArgumentParser, feed: bool = False) -> None:
    parser.add_argument("--api-key", help="the key sent to the service (default: $ARAS_API_KEY)")
    if feed:
        parser.add_argument("--feed-key", help="the key that publishes to the dashboard feed (default: $ARAS_FEED_KEY)")


def from_args(args: argparse.Namespace, starts_service: bool = False) -> Credentials:
    """The keys given, else those of the environment. ``starts_service``: the client starts the service it calls,
    which then takes these keys, and a key not given is generated for it."""
    given = Credentials(
        args.api_key or os.environ.get("ARAS_API_KEY") or None,
        getattr(args, "feed_key", None) or os.environ.get("ARAS_FEED_KEY") or None,
    )
    if not starts_service:
        return given
    fresh = generated()
    return Credentials(given.api_key or fresh.api_key, given.feed_key or fresh.feed_key)


def generated() -> Credentials:
    """New random keys, for a service started for one run."""
    return Credentials(secrets.token_urlsafe(32), secrets.token_urlsafe(32))
