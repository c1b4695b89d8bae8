"""``polarbev bench`` and its stage breakdown, on the CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from polarbev import cli
from polarbev.benchmark import view_transforms
from polarbev.benchmark.end_to_end import Case, input_sets, random_model
from polarbev.benchmark.ring_conv import ring_conv_layers
from polarbev.benchmark.stages import STAGES, eager_breakdown, eager_stages, engine_stages, stage_inputs
from polarbev.inference import optimize

CASE = Case("tiny", 2, 1)


def test_the_stages_compose_to_the_whole_forward():
    device = torch.device("cpu")
    model = random_model(CASE, device)
    images, lidar2img = input_sets(CASE, device, count=1)[0]
    engine = optimize(model, images, lidar2img)
    with torch.inference_mode():
        expected = model(images, lidar2img)
        for stages in (engine_stages(engine), eager_stages(model)):
            assert [name for name, _ in stages] == list(STAGES)
            _, last = stages[-1]
            cartesian = last(*stage_inputs(stages, (images, lidar2img))[-1])
            segmentation = cartesian[0][:, :2]  # engine: stacked maps; eager: the segmentation map first
            torch.testing.assert_close(segmentation, expected["segmentation"], rtol=1e-4, atol=1e-4)


def test_eager_breakdown_times_every_stage():
    device = torch.device("cpu")
    model = random_model(CASE, device)
    images, lidar2img = input_sets(CASE, device, count=1)[0]
    times = eager_breakdown(model, images, lidar2img, variant="eager fp32 reference")
    assert list(times) == list(STAGES)
    assert all(value > 0 for value in times.values())


def test_bench_command_on_the_cpu_writes_json_and_a_table(tmp_path, capsys):
    json_path, markdown_path = tmp_path / "bench.json", tmp_path / "bench.md"
    status = cli.main(
        ["bench", "--device", "cpu", "--quick", "--json", str(json_path), "--markdown", str(markdown_path)]
    )
    assert status == 0
    results = json.loads(json_path.read_text())
    rows = results["cpu"]
    assert [row["variant"] for row in rows] == ["eager fp32 reference", "engine fp32"]
    assert all(row["fps"] > 0 and row["calls"] >= 10 for row in rows)
    assert results["environment"]["device"] == "cpu" and results["environment"]["torch"] == torch.__version__
    printed = capsys.readouterr().out
    assert "| tiny 64x128 T=2 B=1 | engine fp32 |" in printed
    assert markdown_path.read_text() in printed


def test_bench_on_a_missing_gpu_is_a_one_line_error(capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as caught:  # refused as the command line is parsed
        cli.main(["bench", "--device", "cuda"])
    assert caught.value.code == cli.ERROR_STATUS
    assert "no CUDA device is available" in capsys.readouterr().err


def test_ring_conv_layers_list_every_ring_conv_call_of_the_engine():
    """The ring-conv benchmark's shapes come from one engine forward: for the tiny model with T = 2,
    2 iteration blocks x 2, the 7x7/2 stem, 3 ResNet layers of 2 blocks x 2 convs and the merged
    heads' conv make 18 calls, 6 of them (each block's second conv) with the residual fused."""
    case = Case("tiny", 2, 1)
    model = random_model(case, torch.device("cpu"))
    layers = ring_conv_layers(model, *input_sets(case, torch.device("cpu"), count=1)[0])
    assert sum(layers.values()) == 18
    assert sum(count for layer, count in layers.items() if layer.residual) == 6
    assert all(layer.relu for layer in layers)
    stems = [layer for layer in layers if layer.kernel_size == 7]
    assert len(stems) == 1 and stems[0].stride == 2 and layers[stems[0]] == 1
    heads = [layer for layer in layers if layer.out_channels == 3 * model.config.model.feature_channels]
    assert len(heads) == 1


def test_view_transform_report_states_the_papers_two_ratios():
    def rows(fps_by_variant: dict[str, float]) -> list[dict]:
        return [{"variant": v, "median_ms": 1e3 / fps, "fps": fps} for v, fps in fps_by_variant.items()]

    models = {
        "height, polar": rows({"engine fp16": 300.0, "eager bf16 kernels": 90.0}),
        "depth, polar": rows({"engine fp16": 100.0, "eager bf16 kernels": 45.0}),
        "height, rectangular": rows({"engine fp16": 250.0}),
    }
    found = {(row["other"], row["variant"]): row["ratio"] for row in view_transforms.ratios(models)}
    assert found == {
        ("depth, polar", "engine fp16"): 3.0,
        ("depth, polar", "eager bf16 kernels"): 2.0,
        ("height, rectangular", "engine fp16"): 1.2,
    }
    text = view_transforms.markdown(
        {"environment": {"gpu": "x"}, "models": models, "ratios": view_transforms.ratios(models)}
    )
    assert "| height, polar / depth, polar | engine fp16 | 3.00x |" in text


def test_a_view_transform_run_stopped_mid_way_keeps_the_models_it_measured(tmp_path, monkeypatch):
    measured = []

    def fake_measure_case(case, variants, device):
        if len(measured) == 2 * len(view_transforms.VARIANTS):  # the third model: the run is killed here
            raise KeyboardInterrupt
        measured.append(case.preset)
        fps = 100.0 + len(measured)
        return [{"variant": variants[0], "median_ms": 1e3 / fps, "fps": fps}]

    monkeypatch.setattr(view_transforms.torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(view_transforms, "environment", lambda device: {"gpu": "fake"})
    monkeypatch.setattr(view_transforms, "measure_case", fake_measure_case)
    json_path, markdown_path = tmp_path / "transforms.json", tmp_path / "transforms.md"
    with pytest.raises(KeyboardInterrupt):
        view_transforms.main(["--json", str(json_path), "--markdown", str(markdown_path)])

    report = json.loads(json_path.read_text())
    assert list(report["models"]) == ["height, polar", "depth, polar"] and report["complete"] is False
    assert [len(rows) for rows in report["models"].values()] == [len(view_transforms.VARIANTS)] * 2
    assert {row["other"] for row in report["ratios"]} == {"depth, polar"}
    assert "Partial run: not yet measured: height, rectangular." in markdown_path.read_text()


def test_a_result_records_the_command_as_the_user_typed_it(tmp_path):
    (tmp_path / "print_command.py").write_text(
        "from polarbev.benchmark.environment import command_line\nprint(command_line())\n"
    )
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}

    def run(*argv: str) -> str:
        result = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=environment, check=True)
        return result.stdout.strip()

    assert run("-m", "print_command", "--json", "out.json") == "python -m print_command --json out.json"
    assert run(str(tmp_path / "print_command.py"), "--fast") == "polarbev --fast"  # a console script: no module spec
