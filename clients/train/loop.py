"""``aras train segmenter``: the training loop, its checkpoints and its progress bar.

Deterministic for a given seed: the data are rendered from their scenario seeds, the network is initialised from
``seed``, and step ``k``'s batch (which samples, mirrored or not, depth dropped or not) is drawn from the random
stream ``[seed, k]`` alone, so a run resumed from a checkpoint takes the same steps as one never stopped. The
learning rate is a function of the step (linear warm-up, cosine decay) for the same reason.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.train.config import TrainConfig
from clients.train.datasets import load_dataset
from clients.train.samples import Sample, sim_samples
from service.backends.segnet import CLASSES, FAR_WINDOW, IGNORE, INPUT_SIZE, INPUT_TOP, SegNet

BACKGROUND_WEIGHT = 0.3
"""The loss weight of a background pixel against a hazard's 1: hazards are a percent of the pixels, and at equal
weight the network learns to find none; much lower and it paints distractors."""


@dataclass(frozen=True)
class Data:
    inputs: torch.Tensor
    """(N, 5, h, w) float32."""
    labels: torch.Tensor
    """(N, h, w) int64."""


def build_data(config: TrainConfig, progress: bool = False) -> Data:
    """The user datasets (read first: a malformed one fails before anything is rendered), then the simulated
    frames."""
    samples: list[Sample] = []
    for path in config.datasets:
        samples += load_dataset(Path(path), INPUT_SIZE)
    seeds = range(config.first_scenario, config.first_scenario + config.scenarios)
    bar = Progress("frames", len(seeds)) if progress else None
    for done, seed in enumerate(seeds, start=1):
        samples += sim_samples(seed, config.frames_per_scenario)
        if bar is not None:
            bar.update(done, {})
    inputs = torch.from_numpy(np.stack([sample.inputs for sample in samples]))
    labels = torch.from_numpy(np.stack([sample.labels for sample in samples]).astype(np.int64))
    return Data(inputs, labels)


def learning_rate(config: TrainConfig, step: int) -> float:
    warmup = max(1, config.steps // 20)
    if step < warmup:
        return config.lr * (step + 1) / warmup
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * (step - warmup) / max(1, config.steps - warmup)))


HAZARD_CROPS = 0.8
"""Share of crops centred near a hazard pixel (when the sample has one); the others fall anywhere."""


def batch(data: Data, config: TrainConfig, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Step ``step``'s batch, from the random stream ``[seed, step]`` alone: half-size crops (a fully
    convolutional network learns the same from a crop at a quarter of the cost), mostly around hazards, mirrored
    at random, with the depth dropped at random."""
    rng = np.random.default_rng([config.seed, step])
    height, width = data.labels.shape[1:]
    rows, cols = height // 2, width // 2
    inputs = torch.empty((config.batch, data.inputs.shape[1], rows, cols))
    labels = torch.empty((config.batch, rows, cols), dtype=torch.int64)
    for slot, pick in enumerate(rng.integers(0, len(data.labels), config.batch)):
        hazards = np.flatnonzero(((data.labels[pick] > 0) & (data.labels[pick] != IGNORE)).numpy())
        if hazards.size and rng.random() < HAZARD_CROPS:
            row, col = divmod(int(hazards[rng.integers(hazards.size)]), width)
            top = int(np.clip(row - rng.integers(rows), 0, height - rows))
            left = int(np.clip(col - rng.integers(cols), 0, width - cols))
        else:
            top, left = int(rng.integers(height - rows + 1)), int(rng.integers(width - cols + 1))
        inputs[slot] = data.inputs[pick, :, top : top + rows, left : left + cols]
        labels[slot] = data.labels[pick, top : top + rows, left : left + cols]
    mirrored = torch.from_numpy(rng.random(config.batch) < 0.5)
    inputs[mirrored] = inputs[mirrored].flip(-1)
    labels[mirrored] = labels[mirrored].flip(-1)
    inputs[torch.from_numpy(rng.random(config.batch) < config.depth_dropout), 3:] = 0.0
    return inputs, labels


@dataclass
class State:
    model: SegNet
    optimizer: torch.optim.Optimizer
    step: int = 0
    losses: list[float] = dataclasses.field(default_factory=list)
    samples: int = 0
    """Training samples the run draws from (two a simulated frame: its input window and its far window)."""


def new_state(config: TrainConfig) -> State:
    torch.manual_seed(config.seed)
    model = SegNet(config.width)
    return State(model, torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=1e-4))


def save_checkpoint(path: Path, state: State, config: TrainConfig) -> None:
    """Written whole or not at all (a temporary file renamed over the old checkpoint)."""
    payload = {
        "config": dataclasses.asdict(config),
        "step": state.step,
        "losses": state.losses,
        "samples": state.samples,
        "model": state.model.state_dict(),
        "optimizer": state.optimizer.state_dict(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", delete=False) as handle:
        torch.save(payload, handle)
    os.replace(handle.name, path)


class CheckpointError(ValueError):
    """A checkpoint that cannot resume this run; the message names the file."""


def load_checkpoint(path: Path, config: TrainConfig) -> State:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        saved = payload["config"]
        progress = int(payload["step"]), list(payload["losses"]), int(payload["samples"])
    except Exception as error:  # any unreadable file (or one of an older version): named in the error
        raise CheckpointError(f"{path}: not a training checkpoint ({error!r})") from error
    mine = dataclasses.asdict(config)
    differs = [
        key for key in mine if key not in ("steps", "checkpoint_every", "threads") and saved.get(key) != mine[key]
    ]
    if differs:
        raise CheckpointError(f"{path}: saved with other settings ({', '.join(differs)}); resume with the same ones")
    state = new_state(config)
    state.model.load_state_dict(payload["model"])
    state.optimizer.load_state_dict(payload["optimizer"])
    state.step, state.losses, state.samples = progress
    return state


def train_steps(
    state: State,
    data: Data,
    config: TrainConfig,
    until: int,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
) -> State:
    """Steps ``state.step … until - 1``, a checkpoint every ``checkpoint_every`` steps and at the end."""
    weight = torch.ones(len(CLASSES))
    weight[0] = BACKGROUND_WEIGHT
    loss_fn = torch.nn.CrossEntropyLoss(weight=weight, ignore_index=IGNORE)
    state.model.train()
    while state.step < until:
        for group in state.optimizer.param_groups:
            group["lr"] = learning_rate(config, state.step)
        inputs, labels = batch(data, config, state.step)
        loss = loss_fn(state.model(inputs), labels)
        state.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        state.optimizer.step()
        state.losses.append(float(loss.detach()))
        state.step += 1
        if progress is not None:
            progress.update(state.step, {"loss": float(np.mean(state.losses[-20:]))})
        if checkpoint is not None and (state.step % config.checkpoint_every == 0 or state.step == until):
            save_checkpoint(checkpoint, state, config)
    state.model.eval()
    return state


class Progress:
    """A one-line bar on stderr: ``label [####......] done/total  key value  ETA``."""

    def __init__(self, label: str, total: int, first: int = 0) -> None:
        self.label, self.total, self.first, self.started = label, total, first, time.monotonic()

    def update(self, done: int, values: dict[str, float]) -> None:
        elapsed = time.monotonic() - self.started
        rate = (done - self.first) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        filled = round(30 * done / self.total)
        shown = "".join(f"  {key} {value:.4f}" for key, value in values.items())
        eta_text = "--" if math.isnan(eta) else f"{int(eta) // 60}m{int(eta) % 60:02d}s"
        end = "\n" if done >= self.total else ""
        print(
            f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {done}/{self.total}{shown}  ETA {eta_text}",
            end=end,
            file=sys.stderr,
            flush=True,
        )


def train(config: TrainConfig, checkpoint: Path, resume: bool = False, progress: bool = True) -> State:
    """A whole run: a new state (or the checkpoint's, when ``resume`` and it exists), the data, every step left. A
    checkpoint that has every step already is finished without rendering the data again."""
    torch.set_num_threads(config.threads)
    state = load_checkpoint(checkpoint, config) if resume and checkpoint.exists() else None
    if state is not None and state.step >= config.steps:
        return state
    data = build_data(config, progress)
    state = state or new_state(config)
    state.samples = len(data.labels)
    bar = Progress("train", config.steps, state.step) if progress else None
    return train_steps(state, data, config, config.steps, bar, checkpoint)


def model_card(config: TrainConfig, state: State, seconds: float, held_out: dict[str, Any]) -> dict[str, Any]:
    """What the weights file says of itself: classes, input, training data and seeds, held-out IoU."""
    return {
        "name": "segnet, trained on simulated frames only",
        "classes": list(CLASSES),
        "input_size": list(INPUT_SIZE),
        "input_top": INPUT_TOP,
        "far_window": list(FAR_WINDOW),
        "inputs": "RGB; height above the fitted road plane (dm, clipped to [-2, 3]) and where it is known; 0 without",
        "confidence": "c_conf: the class's softmax probability, averaged over a region",
        "parameters": sum(parameter.numel() for parameter in state.model.parameters()),
        "training": {
            "data": "procedurally generated simulator frames (clients/sim/generate.py), no real images; each frame's"
            " input window and far window"
            + (f", plus user datasets {list(config.datasets)}" if config.datasets else ""),
            "scenario_seeds": [config.first_scenario, config.first_scenario + config.scenarios - 1],
            "samples": state.samples,
            "steps_trained": state.step,
            "config": dataclasses.asdict(config),
            "final_loss": float(np.mean(state.losses[-50:])) if state.losses else None,
            "wall_s_of_last_invocation": round(seconds, 1),
        },
        "held_out": held_out,
    }
