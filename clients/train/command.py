"""``aras train segmenter``: arguments, the run, the weights and their model card (JSON beside them)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from clients.sim.generate import HELD_OUT_SEEDS, TUNING_SEED_LIMIT
from clients.train.datasets import DatasetError
from clients.train.loop import CheckpointError, TrainConfig, model_card, train
from service.backends.learned import DEFAULT_WEIGHTS

REGRESSION_SEEDS = (10_000, 10_001)
"""The small held-out set that tests/train checks the shipped weights on (``regression`` in the card)."""
REGRESSION = {"seeds": REGRESSION_SEEDS, "trials": 1, "distances_m": (20.0, 12.0, 6.0), "sensors": ("ideal", "none")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = TrainConfig()
    parser.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS, help="weights file (its card: .json beside it)")
    parser.add_argument("--checkpoint", type=Path, help="checkpoint file (default: the weights' path + .ckpt)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint when it exists")
    parser.add_argument("--dataset", action="append", default=[], help="a user dataset (repeatable; see README)")
    parser.add_argument("--held-out", type=int, default=10, help="held-out scenarios scored for the card (0: none)")
    for field in dataclasses.fields(TrainConfig):
        if field.name != "datasets":
            flag = "--" + field.name.replace("_", "-")
            parser.add_argument(flag, type=type(getattr(defaults, field.name)), default=getattr(defaults, field.name))


def train_command(args: argparse.Namespace) -> int:
    names = [field.name for field in dataclasses.fields(TrainConfig) if field.name != "datasets"]
    config = TrainConfig(**{name: getattr(args, name) for name in names}, datasets=tuple(args.dataset))
    if config.first_scenario + config.scenarios > TUNING_SEED_LIMIT or config.first_scenario < 0:
        print(f"aras train segmenter: scenario seeds must lie in 0-{TUNING_SEED_LIMIT - 1}", file=sys.stderr)
        return 2
    checkpoint = args.checkpoint or args.out.with_name(args.out.name + ".ckpt")
    started = time.monotonic()
    try:
        state = train(config, checkpoint, resume=args.resume)
    except (DatasetError, CheckpointError) as error:
        print(f"aras train segmenter: {error}", file=sys.stderr)
        return 2
    seconds = time.monotonic() - started
    from clients.train.heldout import held_out_iou  # the perception scoring only once there is a model
    from service.backends.learned import LearnedSegmenter
    from service.backends.segnet import load_weights, save_weights

    card = model_card(config, state, seconds, {})
    save_weights(args.out, state.model, card)  # written first so the held-out scoring runs the saved weights
    segmenter = LearnedSegmenter(args.out)
    if args.held_out:
        card["held_out"] = held_out_iou(segmenter, HELD_OUT_SEEDS[: args.held_out])
    card["regression"] = held_out_iou(segmenter, **REGRESSION)
    save_weights(args.out, load_weights(args.out).model, card)
    args.out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    print(json.dumps({"weights": str(args.out), "card": card}, indent=2))
    return 0
