"""Every input a user can get wrong gets a one-line error naming it, what was expected and what came.

Model inputs (:func:`polarbev.model.validation.check_inputs`), the dataset's calibration,
checkpoint files and the checkpoint's config / weights (:func:`polarbev.training.load_model`).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import random
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from nuscenes.nuscenes import NuScenes

from polarbev.config import ImageConfig, PolarBEVConfig, preset, with_model
from polarbev.data import NuScenesBEV
from polarbev.data.synthetic import write_synthetic_dataset
from polarbev.errors import DatasetError, InputValueError, NonFiniteWeightsError
from polarbev.geometry import projection_faults, ring_rig_lidar2img
from polarbev.inference import optimize
from polarbev.model import PolarBEV
from polarbev.model.validation import check_inputs
from polarbev.training.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from polarbev.training.evaluation import evaluate, evaluation_label_sets

SHAPE = (64, 128)  # the tiny preset's input


@contextlib.contextmanager
def raises_one_line(error: type[Exception], *fragments: str) -> Iterator[pytest.ExceptionInfo]:
    """``pytest.raises`` whose message must be one line holding every fragment (literal text)."""
    with pytest.raises(error) as info:
        yield info
    message = str(info.value)
    assert "\n" not in message, f"the message is not one line: {message!r}"
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"


@pytest.fixture(scope="module")
def model() -> PolarBEV:
    return PolarBEV(preset("tiny")).eval()


def inputs(batch: int = 1, cameras: int = 6, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    images = torch.randn(batch, cameras, 3, *SHAPE, generator=torch.Generator().manual_seed(0)).to(dtype)
    lidar2img = ring_rig_lidar2img(max(cameras, 1), SHAPE)[:cameras].expand(batch, cameras, 4, 4).clone()
    return images, lidar2img


# ---------------------------------------------------------------------------------------
# Model inputs: checks of metadata, always on
# ---------------------------------------------------------------------------------------


def test_an_empty_batch_is_rejected(model):
    with raises_one_line(ValueError, "images must have at least one sample (B >= 1)", "got (0, 6, 3, 64, 128)"):
        model(*inputs(batch=0))


def test_no_cameras_is_rejected(model):
    with raises_one_line(ValueError, "images must have at least one camera (N >= 1)", "got (1, 0, 3, 64, 128)"):
        model(*inputs(cameras=0))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_images_of_another_dtype_than_the_parameters_are_rejected(model, dtype):
    images, lidar2img = inputs()
    with raises_one_line(
        TypeError, "images must be float32 (the model's parameter dtype)", f"got {dtype}", f"model.to({dtype})"
    ):
        model(images.to(dtype), lidar2img)


def test_integer_images_other_than_uint8_are_rejected(model):
    images, lidar2img = inputs()
    with raises_one_line(
        TypeError, "images must be uint8 RGB pixels", "or ImageNet-normalised float32", "got torch.int32"
    ):
        model(images.to(torch.int32), lidar2img)
    with raises_one_line(TypeError, "images must be uint8 RGB pixels", "floating point", "got torch.int32"):
        check_inputs(images.to(torch.int32), lidar2img, model.config)


def test_uint8_images_are_taken_by_models_of_any_dtype(model):
    pixels = torch.randint(0, 256, (1, 6, 3, *SHAPE), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    lidar2img = inputs()[1]
    with torch.no_grad():
        single = model(pixels, lidar2img)["segmentation"]
        double = copy.deepcopy(model).double()(pixels, lidar2img.double())["segmentation"]
        with torch.autocast("cpu", dtype=torch.bfloat16):  # float32 normalisation, then the encoder autocast
            mixed = model(pixels, lidar2img)["segmentation"]
    assert double.dtype == torch.float64 and torch.isfinite(mixed.float()).all()
    torch.testing.assert_close(double.float(), single, rtol=1e-4, atol=1e-4)


def test_the_expected_dtype_follows_the_model(model):
    double = copy.deepcopy(model).double()
    images, lidar2img = inputs()
    with raises_one_line(TypeError, "images must be float64 (the model's parameter dtype)", "got torch.float32"):
        double(images, lidar2img)
    check_inputs(images.double(), lidar2img, double.config, torch.float64, torch.device("cpu"))


def test_autocast_checks_against_the_parameter_dtype(model):
    images, lidar2img = inputs()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        outputs = model(images, lidar2img)  # float32 images to a float32 model: right under autocast too
    assert torch.isfinite(outputs["segmentation"].float()).all()


def test_float64_calibration_is_used_as_float32(model):
    images, lidar2img = inputs()
    with torch.no_grad():
        single = model(images, lidar2img)
        double = model(images, lidar2img.double())
    torch.testing.assert_close(double["segmentation"], single["segmentation"])
    with raises_one_line(TypeError, "lidar2img must be float32 or float64", "got torch.float16", "lidar2img.float()"):
        model(images, lidar2img.half())


def test_inputs_on_another_device_than_the_model_are_rejected(model):
    images, lidar2img = inputs()
    with raises_one_line(TypeError, "images and lidar2img must be on the model's device cpu", "got meta and cpu"):
        model(images.to("meta"), lidar2img)
    with raises_one_line(TypeError, "images and lidar2img must be on the model's device cpu", "got cpu and meta"):
        model(images, lidar2img.to("meta"))


def test_metadata_checks_read_no_values(monkeypatch):
    """Without POLARBEV_DEBUG the checks read shapes, dtypes and devices only: meta tensors pass."""
    monkeypatch.delenv("POLARBEV_DEBUG", raising=False)
    images, lidar2img = (tensor.to("meta") for tensor in inputs())
    check_inputs(images, lidar2img, preset("tiny"), torch.float32, torch.device("meta"))


# ---------------------------------------------------------------------------------------
# Calibration that cannot project: a value check, under POLARBEV_DEBUG=1 only
# ---------------------------------------------------------------------------------------


def bad_calibration() -> torch.Tensor:
    """(2, 6, 4, 4): (0, 1) all zero, (0, 3) NaN, (1, 2) a zero depth row, (1, 5) two equal rows (singular)."""
    lidar2img = inputs(batch=2)[1]
    lidar2img[0, 1] = 0.0
    lidar2img[0, 3, 0, 0] = math.nan
    lidar2img[1, 2, 2] = 0.0
    lidar2img[1, 5, 1] = lidar2img[1, 5, 0]
    return lidar2img


def test_the_shared_predicate_flags_each_fault_once():
    faults = projection_faults(bad_calibration())
    assert faults.any(-1).nonzero().tolist() == [[0, 1], [0, 3], [1, 2], [1, 5]]
    assert faults.sum(-1).max() == 1, "a matrix shows one fault"
    assert not projection_faults(ring_rig_lidar2img(12, (224, 480), math.radians(120))).any()
    scaled = ring_rig_lidar2img(2, SHAPE).double() * torch.tensor([1e-3, 1e3]).view(2, 1, 1)
    assert not projection_faults(scaled).any(), "the singular test is free of scale"


def test_calibration_that_cannot_project_is_rejected_under_debug_checks(model, monkeypatch):
    monkeypatch.setenv("POLARBEV_DEBUG", "1")
    images = inputs(batch=2)[0]
    with raises_one_line(
        ValueError,
        "lidar2img has non-finite entries at (batch, camera) [[0, 3]]",
        "a zero depth row (lidar2img[2, :3] = 0: every point at the same depth) at (batch, camera) [[0, 1], [1, 2]]",
        "a singular 3x3 block (lidar2img[:3, :3] cannot separate points) at (batch, camera) [[1, 5]]",
        "expected finite camera projections",
    ):
        model(images, bad_calibration())


def test_without_debug_checks_a_singular_calibration_runs(model, monkeypatch):
    """The default: no value is read, so the cameras whose calibration cannot project see nothing."""
    monkeypatch.delenv("POLARBEV_DEBUG", raising=False)
    lidar2img = inputs()[1]
    lidar2img[0, :, 2] = 0.0
    with torch.no_grad():
        outputs = model(inputs()[0], lidar2img)
    assert torch.isfinite(outputs["segmentation"]).all()


# ---------------------------------------------------------------------------------------
# The dataset's calibration
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nusc(tmp_path_factory: pytest.TempPathFactory) -> NuScenes:
    """One scene of one sample at 160 x 90 pixels (about a second to write)."""
    root = write_synthetic_dataset(
        tmp_path_factory.mktemp("hygiene") / "nuscenes", 1, 1, seed=3, image_size=(160, 90), progress=False
    )
    return NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)


@pytest.mark.parametrize(
    ("camera", "intrinsic", "fault"),
    [
        ("CAM_BACK", [[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 0.0]], "a zero depth row"),
        ("CAM_FRONT_LEFT", [[100.0, 0.0, 80.0], [0.0, 0.0, 45.0], [0.0, 0.0, 1.0]], "a singular 3x3 block"),
        ("CAM_FRONT", [[math.nan, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]], "non-finite entries"),
    ],
)
def test_the_dataset_rejects_calibration_that_cannot_project(nusc, monkeypatch, camera, intrinsic, fault):
    """At construction, naming the calibrated_sensor record, its camera and sample, before any batch."""
    sample = nusc.sample[0]
    sensor = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"][camera])["calibrated_sensor_token"])
    monkeypatch.setitem(sensor, "camera_intrinsic", intrinsic)
    record = f"calibrated_sensor.json: record {sensor['token']}"
    # non-finite entries already fail the record's schema, which names the field; the others its projection
    where = "field 'camera_intrinsic'" if fault == "non-finite entries" else f"({camera} of sample {sample['token']}"
    with raises_one_line(DatasetError, record, where):
        NuScenesBEV(nusc.dataroot, "v1.0-mini", "train", image=ImageConfig(height=64, width=128), nusc=nusc)


# ---------------------------------------------------------------------------------------
# Checkpoint files
# ---------------------------------------------------------------------------------------

UNSAFE_ADVICE = ("weights_only=False", "WeightsUnpickler", "weights_only` set to `False")


class Payload:
    """An object whose unpickling would run code."""

    def __reduce__(self):
        return (print, ("code ran",))


def unreadable_files(tmp_path: Path) -> dict[str, Path]:
    good = save_checkpoint(tmp_path / "good.pt", {"config": {}, "model": {"w": torch.randn(64)}, "step": 0})
    files = {name: tmp_path / f"{name}.pt" for name in ("random", "truncated", "text", "empty", "code")}
    files["random"].write_bytes(random.Random(0).randbytes(4096))
    files["truncated"].write_bytes(good.read_bytes()[:300])
    files["text"].write_bytes(b"hello, this is not a checkpoint\n")
    files["empty"].write_bytes(b"")
    torch.save({"format": "polarbev-checkpoint", "payload": Payload()}, files["code"])
    return files


@pytest.mark.filterwarnings("error")  # no PyTorch warning (asking to file an issue) reaches the user either
def test_unreadable_files_get_one_line_without_unsafe_advice(tmp_path, capsys):
    for name, path in unreadable_files(tmp_path).items():
        with raises_one_line(
            CheckpointError,
            f"{path} is not a readable polarbev checkpoint",
            "expected a file written by `polarbev train`",
            "reading it failed with ",
        ) as info:
            load_checkpoint(path)
        for advice in UNSAFE_ADVICE:
            assert advice not in str(info.value), (name, str(info.value))
        assert len(str(info.value)) < 400, (name, str(info.value))
    assert "code ran" not in capsys.readouterr().out


def test_the_reason_names_what_pytorch_found(tmp_path):
    files = unreadable_files(tmp_path)
    with pytest.raises(CheckpointError, match=r"UnpicklingError: Unsupported global: GLOBAL (builtins\.)?print"):
        load_checkpoint(files["code"])
    with pytest.raises(CheckpointError, match=r"RuntimeError: PytorchStreamReader failed"):
        load_checkpoint(files["truncated"])
    with pytest.raises(CheckpointError, match=r"EOFError: the file ends early"):
        load_checkpoint(files["empty"])


# ---------------------------------------------------------------------------------------
# load_model: the checkpoint's config and weights
# ---------------------------------------------------------------------------------------


def write_checkpoint(path: Path, config: PolarBEVConfig | dict, weights: dict[str, torch.Tensor]) -> Path:
    config = config.to_dict() if isinstance(config, PolarBEVConfig) else config
    return save_checkpoint(path, {"config": config, "model": weights, "step": 3})


def test_weights_of_another_config_get_one_line(model, tmp_path):
    narrow = PolarBEV(with_model(preset("tiny"), feature_channels=16), weights_from_checkpoint=True)
    path = write_checkpoint(tmp_path / "last.pt", preset("tiny"), narrow.state_dict())
    expected = model.state_dict()
    differ = [key for key, value in narrow.state_dict().items() if value.shape != expected[key].shape]
    first = differ[0]
    with raises_one_line(
        CheckpointError,
        f"{path}: the weights do not fit the model its config describes ({len(differ)} tensors differ in shape",
        f"e.g. {first}: checkpoint {tuple(narrow.state_dict()[first].shape)}, config {tuple(expected[first].shape)}",
        "0 missing; 0 unexpected)",
    ):
        load_model(path)


def test_missing_and_unexpected_weights_get_one_line(model, tmp_path):
    weights = dict(model.state_dict())
    removed = list(weights)[-1]
    del weights[removed]
    weights["extra.weight"] = torch.zeros(2)
    path = write_checkpoint(tmp_path / "edited.pt", preset("tiny"), weights)
    with raises_one_line(
        CheckpointError,
        f"{path}: the weights do not fit the model its config describes (0 tensors differ in shape; ",
        f"1 missing, e.g. {removed}; 1 unexpected, e.g. extra.weight)",
    ):
        load_model(path)


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda config: config["model"].update(colour="red"), "unknown ModelConfig field 'colour'"),
        (lambda config: config["model"].update(feature_channels="32"), "expected an integer, got '32'"),
        (lambda config: config.update(extra={}), "unknown config section 'extra'"),
    ],
)
def test_a_config_that_builds_no_model_gets_one_line(model, tmp_path, edit, reason):
    config = preset("tiny").to_dict()
    edit(config)
    path = write_checkpoint(tmp_path / "config.pt", config, model.state_dict())
    with raises_one_line(CheckpointError, f"{path}: its config does not describe a PolarBEV model: ", reason):
        load_model(path)


def test_half_precision_weights_load_into_float32_parameters(model, tmp_path):
    slim = {key: value.half() if value.is_floating_point() else value for key, value in model.state_dict().items()}
    path = write_checkpoint(tmp_path / "slim.pt", preset("tiny"), slim)
    loaded = load_model(path)
    assert {parameter.dtype for parameter in loaded.parameters()} == {torch.float32}
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, slim[key].to(value.dtype), rtol=0, atol=0)
    images, lidar2img = inputs()
    with torch.no_grad():
        assert torch.isfinite(loaded(images, lidar2img)["segmentation"]).all()


def test_load_model_neither_warns_of_random_init_nor_reads_the_pretrained_file(model, tmp_path, caplog):
    """The weights come from the checkpoint: the encoder's random-init warning is wrong there, and
    the training machine's pretrained file need not exist where the checkpoint is loaded."""
    trained_with = with_model(preset("tiny"), pretrained_encoder=str(tmp_path / "gone" / "b0.pth"))
    path = write_checkpoint(tmp_path / "last.pt", trained_with, model.state_dict())
    with caplog.at_level(logging.DEBUG, logger="polarbev"):
        loaded = load_model(path)
    assert not [record for record in caplog.records if record.levelno >= logging.WARNING], caplog.text
    torch.testing.assert_close(loaded.state_dict(), model.state_dict())
    with caplog.at_level(logging.WARNING, logger="polarbev"):
        PolarBEV(preset("tiny"))
    assert "starts from random init" in caplog.text, "a model built for training still warns"


# ---------------------------------------------------------------------------------------
# Non-finite weights, and an evaluation over nothing
# ---------------------------------------------------------------------------------------


def nan_weights(model: PolarBEV) -> tuple[dict[str, torch.Tensor], list[str]]:
    """``model``'s state dict with NaN in two tensors and inf in two more, and those four names."""
    weights = {key: value.clone() for key, value in model.state_dict().items()}
    floating = [key for key, value in weights.items() if value.is_floating_point()]
    spoiled = [floating[0], floating[5], floating[-7], floating[-1]]
    for key, value in zip(spoiled, (math.nan, math.nan, math.inf, -math.inf), strict=True):
        weights[key].view(-1)[0] = value
    return weights, spoiled


def test_load_model_names_the_non_finite_tensors(model, tmp_path):
    weights, spoiled = nan_weights(model)
    path = write_checkpoint(tmp_path / "diverged.pt", preset("tiny"), weights)
    total = sum(value.is_floating_point() for value in weights.values())
    with raises_one_line(
        NonFiniteWeightsError,
        f"{path}: 4 of {total} weight tensors hold NaN or infinite values ({', '.join(spoiled[:3])}, ...)",
        "expected finite weights",
    ):
        load_model(path)


def test_the_engine_reports_non_finite_weights_before_folding(model):
    broken = copy.deepcopy(model)
    broken.load_state_dict(nan_weights(model)[0])
    with raises_one_line(NonFiniteWeightsError, "the model given to optimize: 4 of ", "hold NaN or infinite values"):
        optimize(broken, *inputs())


def test_an_evaluation_over_no_sample_is_an_error(model):
    label_sets = evaluation_label_sets(model.config)
    with raises_one_line(InputValueError, "evaluate: the batches held 0 samples", "expected at least one sample"):
        evaluate(model, [], label_sets, torch.device("cpu"))


def test_eval_of_a_diverged_checkpoint_exits_2_naming_the_tensors(nusc, model, tmp_path, capsys):
    from polarbev.cli import main

    path = write_checkpoint(tmp_path / "diverged.pt", preset("tiny"), nan_weights(model)[0])
    status = main(["eval", "--dataroot", nusc.dataroot, "--checkpoint", str(path), "--no-progress", "--workers", "0"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"polarbev eval: error: {path}: 4 of ") and "NaN or infinite" in lines[0], lines
