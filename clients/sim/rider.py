"""The rider: does what the system recommended, a reaction time late and imperfectly.

ARAS only recommends; a human executes. The rider model has the two effects that matter for closed-loop
safety: a reaction delay (the command acted on is the one recommended ``reaction_delay_s`` ago) and imperfect
tracking (multiplicative Gaussian error per component, plus a small additive wobble so that "hold zero" is not
held perfectly either).
"""

from __future__ import annotations

from collections import deque

import numpy as np

ADDITIVE_SCALE = (0.5, 0.05)
"""Additive noise std per unit ``tracking_noise``, (m/s², rad/s): 0.05 m/s² and 0.005 rad/s at the default 0.1.
Tied to the same knob so ``tracking_noise=0`` is an exact rider."""

TIME_EPS_S = 1e-9
"""Slack on the due time so a recommendation made k control steps ago is not missed to float rounding."""


class Rider:
    """A FIFO of timestamped recommendations ``(t, a, δ̇)``; ``apply(t)`` acts on the newest one that is due."""

    def __init__(
        self,
        reaction_delay_s: float = 0.3,
        tracking_noise: float = 0.1,
        rng: np.random.Generator | None = None,
        initial: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """``initial`` is held until the first recommendation is due; ``rng`` None: a generator seeded 0."""
        if reaction_delay_s < 0 or tracking_noise < 0:
            raise ValueError("reaction_delay_s and tracking_noise must be >= 0")
        self.reaction_delay_s = reaction_delay_s
        self.tracking_noise = tracking_noise
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._pending: deque[tuple[float, float, float]] = deque()
        self._held = initial

    @property
    def lags(self) -> bool:
        """Whether what is recommended at ``t`` is acted on only after ``t``: then ``apply(t)`` never depends on
        ``recommend(t, ...)``, and the two may be called in either order."""
        return self.reaction_delay_s > TIME_EPS_S

    def recommend(self, t: float, accel: float, steer_rate: float) -> None:
        """Queue what the system recommends at time ``t`` (non-decreasing across calls)."""
        self._pending.append((t, accel, steer_rate))

    def apply(self, t: float) -> tuple[float, float]:
        """The ``(a, δ̇)`` the rider applies at ``t``: the latest recommendation made at or before
        ``t - reaction_delay_s`` (else the held one), with tracking noise."""
        while self._pending and self._pending[0][0] + self.reaction_delay_s <= t + TIME_EPS_S:
            _, accel, steer_rate = self._pending.popleft()
            self._held = (accel, steer_rate)
        (scale_a, scale_r), (add_a, add_r) = self.rng.standard_normal((2, 2)) * self.tracking_noise
        accel, steer_rate = self._held
        return (
            float(accel * (1.0 + scale_a) + add_a * ADDITIVE_SCALE[0]),
            float(steer_rate * (1.0 + scale_r) + add_r * ADDITIVE_SCALE[1]),
        )
