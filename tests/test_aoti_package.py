"""The AOTInductor package of the inference engine, built and run on the CPU (the tiny preset).

A package is built once per module by ``polarbev export --aoti`` (about half a minute: the export,
inductor, the C++ build); it must reproduce the float32 engine, run in a fresh process that imports
no model code, and refuse inputs and files it cannot take with errors that say what it expected. The
GPU package (float16, Triton kernels inside, CUDA graph) is exercised by ``polarbev bench
deployment``.
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
import zipfile

import pytest
import torch

from polarbev import PolarBEV, preset
from polarbev.errors import InputTypeError, InputValueError, MissingInputError
from polarbev.export import example_inputs
from polarbev.inference import PackageSpec, load_package, optimize, package_engine
from polarbev.inference.aoti_runner import FORMAT

BATCH = 2


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The package ``polarbev export --aoti`` writes for a fresh tiny model (seeded), and what the
    command printed: (package path, spec, uint8 frames, lidar2img, the float32 engine's outputs on
    them, the command's output)."""
    from polarbev.cli import main

    path = tmp_path_factory.mktemp("package") / "engine.pt2"
    output = io.StringIO()
    torch.manual_seed(0)
    with contextlib.redirect_stdout(output):
        status = main(["export", "--preset", "tiny", "--aoti", str(path), "--device", "cpu", "--batch", str(BATCH)])
    assert status == 0, output.getvalue()
    torch.manual_seed(0)
    model = PolarBEV(preset("tiny")).eval()  # the command's model: the same seed, the same weights
    images, lidar2img = example_inputs(model.config, batch=BATCH, seed=1)
    pixels = ((images * 0.25 + 0.5).clamp(0, 1) * 255).to(torch.uint8)
    expected = optimize(model, pixels, lidar2img)(pixels, lidar2img)
    return path, load_package(path).spec, pixels, lidar2img, expected, output.getvalue()


def test_the_export_command_writes_a_checked_package_and_no_onnx(built):
    path, spec, *_, printed = built
    assert f"float32 engine on cpu for images ({BATCH}, 6, 3, 64, 128) uint8" in printed
    assert "package vs eager float32: vehicle_iou" in printed and "max_logit_difference" in printed
    assert spec.images == (BATCH, 6, 3, 64, 128)
    assert not list(path.parent.glob("*.onnx"))


def test_the_package_reproduces_the_engine(built):
    path, spec, pixels, lidar2img, expected, _ = built
    assert spec.images == tuple(pixels.shape) and spec.dtype == "float32" and spec.device == "cpu"
    outputs = load_package(path)(pixels, lidar2img)
    for name in ("segmentation", "offset", "centerness", "heights"):
        torch.testing.assert_close(outputs[name], expected[name], rtol=1e-4, atol=1e-4)
    for name in ("segmentation", "offset", "centerness"):
        torch.testing.assert_close(outputs["polar"][name], expected["polar"][name], rtol=1e-4, atol=1e-4)
    assert outputs["auxiliary"] == []
    float64 = load_package(path)(pixels, lidar2img.double())  # calibration converted, as the engine does
    torch.testing.assert_close(float64["segmentation"], outputs["segmentation"])


FRESH_PROCESS = """
import json, sys, torch
from polarbev.inference import load_package
engine = load_package(sys.argv[1])
images, lidar2img = torch.load(sys.argv[2])
out = engine(images, lidar2img)
torch.save(out["segmentation"], sys.argv[3])
print(json.dumps(sorted(name for name in sys.modules if name.startswith("polarbev"))))
"""


def test_a_fresh_process_runs_the_package_without_the_model_code(built, tmp_path):
    path, _, pixels, lidar2img, expected, _ = built
    torch.save((pixels, lidar2img), tmp_path / "inputs.pt")
    result = subprocess.run(
        [sys.executable, "-c", FRESH_PROCESS, str(path), str(tmp_path / "inputs.pt"), str(tmp_path / "out.pt")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    modules = json.loads(result.stdout.strip().splitlines()[-1])
    assert "polarbev.inference.aoti_runner" in modules
    loaded = {"polarbev.model", "polarbev.ops", "polarbev.kernels", "polarbev.reference", "polarbev.inference.engine"}
    assert not loaded & set(modules), modules
    torch.testing.assert_close(torch.load(tmp_path / "out.pt"), expected["segmentation"], rtol=1e-4, atol=1e-4)


def wrong_inputs(pixels, lidar2img):
    """(images, lidar2img, error type, start of the message) the package must refuse."""
    nan = lidar2img.clone()
    nan[0, 1, 2, 3] = float("nan")
    return [
        (pixels.float(), lidar2img, InputTypeError, "images must be uint8 RGB pixels"),
        (pixels[:, :-1], lidar2img, InputValueError, "images must have shape"),
        (torch.cat([pixels, pixels]), lidar2img, InputValueError, "images must have shape"),
        (pixels[..., :-8], lidar2img, InputValueError, "images must have shape"),
        (pixels.numpy(), lidar2img, InputTypeError, "images must be a torch.Tensor"),
        (pixels, lidar2img.half(), InputTypeError, "lidar2img must be float32 or float64"),
        (pixels, lidar2img[:, :, :3], InputValueError, "lidar2img must have shape"),
        (pixels, nan, InputValueError, "lidar2img must be finite"),
        (pixels.to("meta"), lidar2img, InputTypeError, "images must be on cpu or in host memory"),
    ]


def test_inputs_the_package_cannot_take_are_refused_before_it_runs(built):
    path, _, pixels, lidar2img, *_ = built
    engine = load_package(path)
    for images, calibration, error, message in wrong_inputs(pixels, lidar2img):
        with pytest.raises(error, match="^" + message.replace("(", r"\(")):
            engine(images, calibration)
    with pytest.raises(InputValueError, match=rf"\({BATCH}, 6, 3, 64, 128\).*polarbev export --aoti --batch"):
        engine(pixels[:, :, :, :-1], lidar2img)


def test_files_that_are_not_packages_are_refused_clearly(built, tmp_path):
    path, *_ = built
    with pytest.raises(MissingInputError, match="no AOTInductor package at"):
        load_package(tmp_path / "missing.pt2")
    truncated = tmp_path / "truncated.pt2"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputValueError, match="is not an AOTInductor package"):
        load_package(truncated)
    other = tmp_path / "other.pt2"
    with zipfile.ZipFile(other, "w") as archive:
        archive.writestr("notes.txt", "not a model")
    with pytest.raises(InputValueError, match="cannot load this package"):
        load_package(other)


def test_a_spec_of_another_format_or_unreadable_is_refused(built, tmp_path):
    _, spec, *_ = built
    assert PackageSpec.from_json(spec.to_json(), tmp_path) == spec
    fields = json.loads(spec.to_json())
    with pytest.raises(InputValueError, match=f"package format 99, this polarbev reads format {FORMAT}"):
        PackageSpec.from_json(json.dumps({**fields, "format": 99}), tmp_path)
    with pytest.raises(InputValueError, match=r"unreadable polarbev\.spec metadata"):
        PackageSpec.from_json(json.dumps({k: v for k, v in fields.items() if k != "images"}), tmp_path)
    with pytest.raises(InputValueError, match=r"unreadable polarbev\.spec metadata"):
        PackageSpec.from_json("{not json", tmp_path)


def test_a_package_name_must_end_in_pt2_and_a_failed_build_writes_nothing(built, tmp_path, monkeypatch):
    _, _, pixels, lidar2img, *_ = built
    model = PolarBEV(preset("tiny")).eval()
    with pytest.raises(InputValueError, match=r"must end in \.pt2"):
        package_engine(model, pixels, lidar2img, tmp_path / "engine.onnx")

    def failing_build(program, package_path, inductor_configs):
        with open(package_path, "wb") as file:
            file.write(b"half a package")
        raise RuntimeError("inductor failed")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", failing_build)
    target = tmp_path / "kept.pt2"
    target.write_bytes(b"the previous package")
    with pytest.raises(RuntimeError, match="inductor failed"):
        package_engine(model, pixels, lidar2img, target)
    assert target.read_bytes() == b"the previous package"
    assert sorted(item.name for item in tmp_path.iterdir()) == ["kept.pt2"]


def test_the_deployment_bench_times_a_fresh_process_running_the_package(built, tmp_path):
    from polarbev.benchmark.deployment import FRESH, RESTART_METHOD, Workspace, restart_variant
    from polarbev.benchmark.registry import Context

    path, *_ = built
    context = Context(torch.device("cpu"), quick=True, cache_root=tmp_path, workers=1)
    measured = restart_variant(FRESH, None, "inductor").measure(context, Workspace(tmp_path, path))
    assert measured.timing.method == RESTART_METHOD and 0 < measured.timing.median_ms < 300_000
    assert "polarbev.model" not in measured.facts["polarbev_modules"]
