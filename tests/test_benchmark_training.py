"""The training-step rate benchmark on the CPU: tiny preset, a tiny synthetic dataset."""

import itertools
import math
import multiprocessing

import pytest
import torch

import polarbev
from polarbev.benchmark.training import (
    LABEL_SET,
    TrainingStep,
    camera_size_for,
    device_batches,
    measure_step_rate,
    random_training_batch,
    synthetic_dataset,
    training_loader,
    training_rates,
)
from polarbev.data.transforms import resize_crop_for
from polarbev.demo import VERSION, DatasetSpec

TINY = polarbev.preset("tiny")
TRAIN_SAMPLES = 4
"""Samples of the fixture's train split: one train scene of 4 keyframes (the other scene is val)."""


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    return synthetic_dataset(TINY, tmp_path_factory.mktemp("cache"), scenes=2, samples_per_scene=4, workers=1)


def test_camera_size_is_the_smallest_render_the_input_takes_without_upscaling():
    assert camera_size_for(polarbev.preset("default").image) == (480, 270)
    image = TINY.image
    width, height = camera_size_for(image)
    assert (width, height) == (128, 72)
    resize = resize_crop_for(width, height, image)
    assert resize.scale == 1.0
    demo_width, demo_height = DatasetSpec().camera_size
    assert resize.crop_top == image.crop_top == resize_crop_for(demo_width, demo_height, image).crop_top
    assert resize_crop_for(width - 16, height - 9, image).scale > 1, "the next smaller 16:9 render is upscaled"


def test_random_batch_has_the_layout_of_a_loader_batch(dataroot):
    loader = training_loader(TINY, dataroot, VERSION, "train", batch=2, workers=0)
    real = next(iter(loader))
    fake = random_training_batch(TINY, 2, torch.Generator().manual_seed(0), "cpu")
    assert real["images"].shape == (2, 6, 3, TINY.image.height, TINY.image.width)
    for key in ("images", "lidar2img"):
        assert (fake[key].shape, fake[key].dtype) == (real[key].shape, real[key].dtype), key
    for key, value in fake["targets"][LABEL_SET].items():
        expected = real["targets"][LABEL_SET][key]
        assert (value.shape, value.dtype) == (expected.shape, expected.dtype), key


def test_loader_batches_cycle_over_epochs(dataroot):
    loader = training_loader(TINY, dataroot, VERSION, "train", batch=2, workers=0)
    assert len(loader) == TRAIN_SAMPLES // 2
    batches = list(itertools.islice(device_batches(loader, torch.device("cpu")), 5))
    tokens = [token for batch in batches for token in batch["sample_token"]]
    assert len(set(tokens[:4])) == len(set(tokens[4:8])) == 4, "each epoch holds every sample once"
    assert set(tokens[:4]) == set(tokens[4:8])


def test_training_step_changes_the_weights_and_keeps_the_callers_random_state():
    state = torch.get_rng_state()
    step = TrainingStep(TINY, "fp32", "cpu", seed=3)
    assert torch.equal(torch.get_rng_state(), state)
    twin = TrainingStep(TINY, "fp32", "cpu", seed=3)
    assert all(torch.equal(a, b) for a, b in zip(step.model.parameters(), twin.model.parameters(), strict=True))
    before = [parameter.detach().clone() for parameter in step.parameters]
    loss = step(random_training_batch(TINY, 1, torch.Generator().manual_seed(0), "cpu"))
    assert loss.shape == () and math.isfinite(loss.item())
    changed = [not torch.equal(old, new) for old, new in zip(before, step.parameters, strict=True)]
    assert sum(changed) > len(changed) // 2, f"only {sum(changed)} of {len(changed)} parameters moved"


def test_unknown_precision_is_rejected():
    with pytest.raises(ValueError, match="precision must be one of"):
        TrainingStep(TINY, "fp16", "cpu")


def test_measure_step_rate_runs_warmup_then_timed_steps():
    calls = []
    batches = itertools.repeat({"images": torch.zeros(3, 6, 3, 8, 8)})
    rate = measure_step_rate(calls.append, batches, steps=4, warmup=2, device="cpu")
    assert len(calls) == 6
    assert (rate["steps"], rate["batch"]) == (4, 3)
    assert rate["samples_per_s"] == pytest.approx(3 / rate["step_ms"] * 1e3)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        measure_step_rate(calls.append, batches, steps=0, warmup=0, device="cpu")


@pytest.mark.parametrize(("workers", "precision"), [(0, "fp32"), (1, "bf16")])
def test_training_rates_measure_both_modes(dataroot, workers, precision):
    rates = training_rates(
        TINY, dataroot, VERSION, "train", batch=2, precision=precision, workers=workers, steps=2, warmup=1, device="cpu"
    )
    for mode in ("gpu_only", "data_loader"):
        rate = rates[mode]
        assert (rate["steps"], rate["batch"]) == (2, 2), mode
        assert math.isfinite(rate["samples_per_s"]) and rate["samples_per_s"] > 0, mode
        assert rate["samples_per_s"] == pytest.approx(2 / rate["step_ms"] * 1e3), mode
    ratio = rates["data_loader"]["samples_per_s"] / rates["gpu_only"]["samples_per_s"]
    assert rates["data_bound_fraction"] == pytest.approx(1 - ratio)
    expected = {"batch": 2, "precision": precision, "workers": workers, "device": "cpu", "device_name": "cpu"}
    assert {key: rates[key] for key in expected} == expected
    assert not multiprocessing.active_children(), "the loader's workers are shut down"


def test_a_split_smaller_than_one_batch_is_a_clear_error(dataroot):
    with pytest.raises(ValueError, match=f"has {TRAIN_SAMPLES} samples, fewer than one batch of {TRAIN_SAMPLES + 1}"):
        training_rates(TINY, dataroot, VERSION, "train", batch=TRAIN_SAMPLES + 1, workers=0, device="cpu")
