"""The settings of a training run (``aras train segmenter``'s options), apart so the command line loads no torch."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 700
    batch: int = 16
    lr: float = 3e-3
    seed: int = 0
    first_scenario: int = 0
    """Generated scenario seeds ``first_scenario …`` (all below the held-out range)."""
    scenarios: int = 400
    frames_per_scenario: int = 4
    width: int = 16
    depth_dropout: float = 0.3
    """Share of training samples whose depth channels are zeroed, so the network works without depth too."""
    datasets: tuple[str, ...] = ()
    """User datasets (``clients.train.datasets``), trained on beside the simulated frames."""
    checkpoint_every: int = 100
    threads: int = 1
