"""``aras train segmenter``: arguments, the run, the weights and their model card (JSON beside them)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.train.config import TrainConfig

if TYPE_CHECKING:
    from service.backends.segnet import SegNet

REGRESSION_SEEDS = (10_000, 10_001)
"""The small held-out set that tests/train checks the shipped weights on (``regression`` in the card)."""
REGRESSION = {"seeds": REGRESSION_SEEDS, "trials": 1, "distances_m": (20.0, 12.0, 6.0), "sensors": ("ideal", "none")}


_DESTS = {"scenarios": "scenario_count"}
"""Options spelled apart from their TrainConfig field: ``aras``'s ``--scenarios`` is always a list of files."""


def _dest(name: str) -> str:
    return _DESTS.get(name, name)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = TrainConfig()
    parser.add_argument("--out", type=Path, help="weights file, its card .json beside it (default: the shipped one)")
    parser.add_argument("--checkpoint", type=Path, help="checkpoint file (default: the weights' path + .ckpt)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint when it exists")
    parser.add_argument("--dataset", action="append", default=[], help="a user dataset (repeatable; see README)")
    parser.add_argument("--held-out", type=int, default=10, help="held-out scenarios scored for the card (0: none)")
    for field in dataclasses.fields(TrainConfig):
        if field.name != "datasets":
            flag = "--" + _dest(field.name).replace("_", "-")
            parser.add_argument(flag, type=type(getattr(defaults, field.name)), default=getattr(defaults, field.name))


def train_command(args: argparse.Namespace) -> int:
    # Imported here: the parser that lists this command must not load torch and the simulator.
    from clients.sim.generate import TUNING_SEED_LIMIT
    from clients.train.datasets import DatasetError
    from clients.train.loop import CheckpointError, model_card, train
    from service.backends.learned import DEFAULT_WEIGHTS

    names = [field.name for field in dataclasses.fields(TrainConfig) if field.name != "datasets"]
    config = TrainConfig(**{name: getattr(args, _dest(name)) for name in names}, datasets=tuple(args.dataset))
    if config.first_scenario + config.scenarios > TUNING_SEED_LIMIT or config.first_scenario < 0:
        print(f"aras train segmenter: scenario seeds must lie in 0-{TUNING_SEED_LIMIT - 1}", file=sys.stderr)
        return 2
    out = args.out or DEFAULT_WEIGHTS
    checkpoint = args.checkpoint or out.with_name(out.name + ".ckpt")
    started = time.monotonic()
    try:
        state = train(config, checkpoint, resume=args.resume)
    except (DatasetError, CheckpointError) as error:
        print(f"aras train segmenter: {error}", file=sys.stderr)
        return 2
    seconds = time.monotonic() - started
    card = score_card(out, state.model, model_card(config, state, seconds, {}), args.held_out)
    print(json.dumps({"weights": str(out), "card": card}, indent=2))
    return 0


def score_card(weights: Path, model: SegNet, card: dict[str, Any], held_out: int) -> dict[str, Any]:
    """``card`` with the held-out IoU of ``model`` served as ``card`` says (on the first ``held_out`` held-out
    seeds, none for 0) and the regression set's; the weights and card are written to ``weights`` and beside it."""
    from clients.sim.generate import HELD_OUT_SEEDS
    from clients.train.heldout import held_out_iou
    from service.backends.learned import LearnedSegmenter
    from service.backends.segnet import save_weights

    save_weights(weights, model, card)  # written first so the held-out scoring runs the saved weights
    # Scored in float32, the reference a served bfloat16 network is held to (tests/service/test_learned_segmenter.py).
    segmenter = LearnedSegmenter(weights, precision="float32")
    card = dict(card)
    if held_out:
        card["held_out"] = held_out_iou(segmenter, HELD_OUT_SEEDS[:held_out])
    card["regression"] = held_out_iou(segmenter, **REGRESSION)
    save_weights(weights, model, card)
    weights.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    return card
