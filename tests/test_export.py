"""ONNX export (both exporters) checked with onnxruntime, shape validation, and torch.export."""

import errno
from pathlib import Path

import pytest
import torch

from polarbev import PolarBEV, preset
from polarbev.config import with_model
from polarbev.errors import DiskFullError
from polarbev.export import (
    FlatOutputs,
    OnnxPolarBEV,
    compare_onnx,
    custom_ops_in,
    example_inputs,
    export_onnx,
    export_program,
)
from polarbev.runtime import set_backend

MAX_ABS_DIFF = 1e-3
"""fp32 bound on |onnxruntime - PyTorch| for every output (measured: about 1e-5)."""


@pytest.fixture(scope="module")
def model():
    """The tiny model, its segmentation bias set so that about half the cells are vehicles (so the
    IoU between the two argmax maps is not trivially 1 on empty maps)."""
    torch.manual_seed(0)
    model = PolarBEV(preset("tiny")).eval()
    with torch.no_grad():
        logits = FlatOutputs(model)(*example_inputs(model.config, batch=2, seed=1))[0]
        model.heads.segmentation[-1].bias[1] -= (logits[:, 1] - logits[:, 0]).median()
    return model


def check_against_pytorch(model, runner, batches):
    for batch in batches:
        images, lidar2img = example_inputs(model.config, batch=batch, seed=batch)
        report = compare_onnx(model, runner, images, lidar2img)
        print(batch, report)
        assert max(value for key, value in report.items() if key.startswith("max_abs")) < MAX_ABS_DIFF
        assert report["vehicle_samples"] == batch and report["segmentation_iou"] >= 0.99, report
        vehicles = runner(images, lidar2img)["segmentation"].argmax(1).mean()
        assert 0.05 < vehicles < 0.95, "the check must compare non-trivial maps"


@pytest.fixture(scope="module")
def runner(model, tmp_path_factory):
    """The tiny model exported by the default (dynamo) exporter, in onnxruntime."""
    return OnnxPolarBEV(export_onnx(model, tmp_path_factory.mktemp("onnx") / "tiny.onnx"))


def test_onnx_matches_pytorch_for_any_batch(model, runner):
    assert runner.config == model.config
    assert runner.input_shapes["images"][1:] == (6, 3, 64, 128)
    check_against_pytorch(model, runner, (1, 3))


def test_wrong_input_shapes_are_rejected_with_the_expected_shape(model, runner, tmp_path):
    with pytest.raises(ValueError, match=r"\(B, 6, 3, 64, 128\)"):
        export_onnx(model, tmp_path / "bad.onnx", example=(torch.zeros(2, 6, 3, 60, 128), torch.zeros(2, 6, 4, 4)))
    with pytest.raises(ValueError, match="batch of at least 2"):
        export_program(model, example_inputs(model.config, batch=1))
    images, lidar2img = example_inputs(model.config, batch=2)
    with pytest.raises(ValueError, match=r"images must be \(B, 6, 3, 64, 128\) .* got \(2, 6, 3, 128, 64\)"):
        runner(images.transpose(-1, -2), lidar2img)
    with pytest.raises(ValueError, match=r"camera/batch mismatch: .* lidar2img is \(2, 5\)"):
        runner(images, lidar2img[:, :5])
    with pytest.raises(ValueError, match="batch mismatch"):
        runner(images, lidar2img[:1])
    with pytest.raises(TypeError, match=r"images must be float32 \(the exported graph's input dtype\)"):
        runner(images.double(), lidar2img)
    with pytest.raises(ValueError, match=r"images must have at least one sample \(B >= 1\)"):
        runner(images[:0], lidar2img[:0])  # onnxruntime itself dies of SIGFPE on an empty batch


@pytest.mark.parametrize(
    ("opset", "exporter", "error", "message"),
    [
        (99, "dynamo", ValueError, r"opset must be in 16\.\.\d+ for the dynamo exporter .* got 99"),
        (15, "torchscript", ValueError, r"opset must be in 16\.\.\d+ for the torchscript exporter .* got 15"),
        ("18", "dynamo", TypeError, r"opset must be an integer, got str '18'"),
        (18, "onnx", ValueError, r"exporter must be 'dynamo' or 'torchscript', got 'onnx'"),
    ],
)
def test_export_arguments_out_of_range_are_refused_before_exporting(model, tmp_path, opset, exporter, error, message):
    with pytest.raises(error, match=message):
        export_onnx(model, tmp_path / "never.onnx", opset=opset, exporter=exporter)
    assert not (tmp_path / "never.onnx").exists()


@pytest.mark.parametrize("exporter", ["torchscript", "dynamo"])
def test_an_export_that_fills_the_disk_keeps_the_previous_file_and_leaves_no_temporary(
    model, tmp_path, monkeypatch, exporter
):
    previous = tmp_path / "model.onnx"
    previous.write_bytes(b"the previous export")

    def export_filling_the_disk(module, args, f=None, **kwargs):
        if f is None:  # the dynamo exporter returns a program whose save writes the file
            return type("Program", (), {"save": lambda self, name: export_filling_the_disk(module, args, name)})()
        Path(f).write_bytes(b"half an ONNX file")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch.onnx, "export", export_filling_the_disk)
    with pytest.raises(
        DiskFullError, match=r"^disk full: writing .*model\.onnx failed .* the previous model\.onnx is intact$"
    ):
        export_onnx(model, previous, exporter=exporter)
    assert previous.read_bytes() == b"the previous export"
    assert sorted(tmp_path.iterdir()) == [previous], "the temporary file must be removed"


def test_torch_export_runs_any_batch_and_keeps_the_fused_ops_as_custom_ops(model, monkeypatch, tmp_path):
    """On CPU the reference path exports to aten ops. Where the kernels dispatch (CUDA; on CPU the
    Triton interpreter stands in while tracing) the graph calls torch.ops.polarbev.*, which survive
    save/load and, run on CPU, execute their reference implementation."""
    images, lidar2img = example_inputs(model.config, batch=3, seed=4)
    with torch.no_grad():
        expected = FlatOutputs(model)(images, lidar2img)
    reference_program = export_program(model)
    assert custom_ops_in(reference_program) == set()
    targets = {str(node.target) for node in reference_program.graph.nodes}
    assert not any("layer_norm" in target for target in targets), "the deep-supervision heads are training-only"
    pytest.importorskip("triton")
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    with set_backend("triton"):
        fused_program = export_program(model)
    monkeypatch.delenv("TRITON_INTERPRET")
    assert custom_ops_in(fused_program) == {
        "polarbev::polar_sample",
        "polarbev::polar_to_cartesian",
        "polarbev::ring_conv2d",
    }
    torch.export.save(fused_program, tmp_path / "tiny.pt2")
    for program in (reference_program, torch.export.load(tmp_path / "tiny.pt2")):
        with torch.no_grad():
            got = program.module()(images, lidar2img)
        for a, b in zip(got, expected, strict=True):
            torch.testing.assert_close(a, b)


def test_export_command_with_the_torchscript_exporter_passes_its_check(tmp_path, capsys):
    from polarbev.cli import main

    onnx_path = tmp_path / "cli.onnx"
    assert main(["export", "--preset", "tiny", "--output", str(onnx_path), "--exporter", "torchscript"]) == 0
    printed = capsys.readouterr().out
    assert "segmentation_iou" in printed and onnx_path.is_file()


def test_the_depth_based_model_exports_through_torch_export_and_refuses_onnx_clearly(tmp_path):
    torch.manual_seed(0)
    model = PolarBEV(with_model(preset("tiny"), view_transform="depth")).eval()
    with pytest.raises(ValueError, match="ONNX export covers the height-based view transform only"):
        export_onnx(model, tmp_path / "depth.onnx")
    images, lidar2img = example_inputs(model.config, batch=2, seed=3)
    with torch.no_grad():
        expected = FlatOutputs(model)(images, lidar2img)
        got = export_program(model).module()(images, lidar2img)
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b)
