"""The dashboard feed: the latest step a closed loop published, kept in this process's memory.

It holds one entry (the latest; a dashboard shows only that) and a counter, so its memory is bounded by one
post's field limits. It is the only state the dashboard adds, it is per process (behind a load balancer, point
the publisher and the page at one replica), and /reason, /riskmap and /plan never read it. It stores whatever
the HTTP layer hands it: the post's schema belongs to that layer, which this one does not import.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

Post = TypeVar("Post")


@dataclass(frozen=True)
class Published(Generic[Post]):
    post: Post
    seq: int
    """1 for the first post this process received, then counting up."""


class DashboardFeed(Generic[Post]):
    def __init__(self) -> None:
        self._latest: Published[Post] | None = None
        self._published = 0

    def publish(self, post: Post) -> int:
        """Store ``post`` as the latest entry; its sequence number."""
        self._published += 1
        self._latest = Published(post, self._published)
        return self._published

    @property
    def published(self) -> int:
        """Posts received since the process started."""
        return self._published

    @property
    def latest(self) -> Published[Post] | None:
        return self._latest
