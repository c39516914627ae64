"""The training loop on a handful of simulated frames for a few steps: it learns, resumes, and repeats itself."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from clients.train import loop
from clients.train.config import TrainConfig
from clients.train.loop import (
    CheckpointError,
    build_data,
    load_checkpoint,
    new_state,
    save_checkpoint,
    train,
    train_steps,
)
from clients.train.samples import sim_samples
from service.backends.segnet import CLASSES, INPUT_SIZE

CONFIG = TrainConfig(steps=8, batch=4, lr=3e-3, scenarios=2, frames_per_scenario=2, checkpoint_every=4)


@pytest.fixture(scope="module")
def data():
    return build_data(CONFIG)


def test_simulated_samples_are_the_same_for_the_same_seed_and_have_hazards():
    first, again = sim_samples(3, 2), sim_samples(3, 2)
    assert len(first) == 4  # each frame's input window and far window, as the service gives both to the network
    for one, other in zip(first, again):
        assert (one.inputs == other.inputs).all() and (one.labels == other.labels).all()
    width, height = INPUT_SIZE
    for sample in first:
        assert sample.inputs.shape == (5, height, width) and sample.labels.shape == (height, width)
        assert sample.labels.max() < len(CLASSES)
    assert any((sample.labels > 0).any() for sample in first)
    assert not (first[0].inputs == first[1].inputs).all()


def test_held_out_scenario_seeds_are_refused():
    with pytest.raises(ValueError, match="held out"):
        sim_samples(10_000, 1)


def test_the_loss_falls(data):
    state = train_steps(new_state(CONFIG), data, CONFIG, CONFIG.steps)
    assert sum(state.losses[-2:]) < sum(state.losses[:2])


def test_a_resumed_run_reaches_the_same_state_as_one_never_stopped(data, tmp_path):
    straight = train_steps(new_state(CONFIG), data, CONFIG, CONFIG.steps)
    checkpoint = tmp_path / "run.ckpt"
    train_steps(new_state(CONFIG), data, CONFIG, 4, checkpoint=checkpoint)
    resumed = train_steps(load_checkpoint(checkpoint, CONFIG), data, CONFIG, CONFIG.steps)
    assert resumed.step == straight.step == CONFIG.steps
    assert resumed.losses == straight.losses
    for key, value in straight.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[key]), key


def test_a_checkpoint_of_other_settings_or_no_checkpoint_is_refused_naming_the_file(data, tmp_path):
    checkpoint = tmp_path / "run.ckpt"
    save_checkpoint(checkpoint, new_state(CONFIG), CONFIG)
    with pytest.raises(CheckpointError, match=r"run\.ckpt.*seed"):
        load_checkpoint(checkpoint, dataclasses.replace(CONFIG, seed=1))
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"garbage\.ckpt"):
        load_checkpoint(garbage, CONFIG)


def test_a_checkpoint_with_every_step_finishes_without_rendering_the_data_again(data, tmp_path, monkeypatch):
    checkpoint = tmp_path / "run.ckpt"
    done = train_steps(new_state(CONFIG), data, CONFIG, CONFIG.steps, checkpoint=checkpoint)

    def no_data(*args: object) -> None:
        raise AssertionError("the data were built again")

    monkeypatch.setattr(loop, "build_data", no_data)
    finished = train(CONFIG, checkpoint, resume=True, progress=False)
    assert finished.step == CONFIG.steps and finished.losses == done.losses
