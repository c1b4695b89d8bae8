"""Nothing a user saved is overwritten without being asked: a new run into a folder that holds a run
refuses at start, touching nothing, and names ``--resume`` and ``--overwrite``; ``--overwrite``
replaces the run, leaving none of its files to mix into the new one's."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from polarbev import cli
from polarbev.ablation import plan_runs
from polarbev.ablation.runner import Execution, train_config
from polarbev.ablation.store import AblationSettings, RunFolder
from polarbev.config import preset
from polarbev.errors import OptionError, RunFolderError
from polarbev.training import TrainConfig, load_checkpoint, train
from polarbev.training.metrics_log import MetricsLog


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scenes of two samples (one train, one val scene), 64 x 36 cameras."""
    from polarbev.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("run-folder") / "synthetic"
    return write_synthetic_dataset(
        root, num_scenes=2, samples_per_scene=2, seed=1, image_size=(64, 36), workers=1, progress=False
    )


def train_args(dataroot: Path, output_dir: Path, *extra: str) -> list[str]:
    """``polarbev train`` of one step of the tiny preset, for :func:`polarbev.cli.main`."""
    return [
        *("train", "--dataroot", str(dataroot), "--version", "v1.0-mini", "--output-dir", str(output_dir)),
        *("--preset", "tiny", "--steps", "1", "--batch-size", "2", "--global-batch", "0", "--workers", "0"),
        *("--log-every", "1", "--max-val-samples", "2", "--no-progress", *extra),
    ]


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every file in ``folder``: its bytes and modification time."""
    return {path.name: (path.read_bytes(), path.stat().st_mtime_ns) for path in folder.iterdir()}


def old_run(folder: Path, *names: str) -> dict[str, tuple[bytes, int]]:
    """A folder holding the files ``names`` of an earlier run (metrics of 50 steps); its snapshot."""
    folder.mkdir()
    for name in names:
        rows = [{"step": step, "total": 1.0 / step} for step in range(1, 51)]
        text = "".join(json.dumps(row) + "\n" for row in rows) if name.endswith(".jsonl") else f"old {name}"
        (folder / name).write_text(text)
    return snapshot(folder)


@pytest.mark.parametrize(
    ("held", "ways"),
    [
        (("last.pt", "metrics.jsonl"), "continue it with --resume {folder}/last.pt, or replace it with --overwrite"),
        (("metrics.jsonl",), "but no checkpoint to continue from: replace them with --overwrite"),
        (("step1000.pt",), "continue it with --resume {folder}/step1000.pt, or replace it with --overwrite"),
    ],
    ids=["last.pt", "metrics-only", "other-checkpoint"],
)
def test_a_new_run_into_a_folder_holding_a_run_is_refused_touching_nothing(dataroot, tmp_path, capsys, held, ways):
    folder = tmp_path / "run"
    before = old_run(folder, *held)
    assert cli.main(train_args(dataroot, folder)) == cli.ERROR_STATUS
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"polarbev train: error: {folder} already holds "), err
    assert f"({', '.join(held)})" in err and ways.format(folder=folder) in err, err
    assert snapshot(folder) == before, "a refused run must neither write nor delete"


def test_the_python_api_refuses_the_same_way(dataroot, tmp_path):
    folder = tmp_path / "run"
    before = old_run(folder, "last.pt")
    cfg = TrainConfig(dataroot=str(dataroot), output_dir=str(folder), version="v1.0-mini", preset="tiny", steps=1)
    with pytest.raises(RunFolderError, match=r"already holds a training run \(last\.pt\)") as caught:
        train(cfg)
    assert isinstance(caught.value, FileExistsError)
    assert snapshot(folder) == before


def test_resuming_another_runs_checkpoint_into_a_folder_holding_a_run_is_refused(dataroot, tmp_path, capsys):
    other, folder = tmp_path / "other", tmp_path / "run"
    old_run(other, "last.pt")
    before = old_run(folder, "last.pt", "metrics.jsonl")
    cfg = TrainConfig(
        dataroot=str(dataroot), output_dir=str(folder), version="v1.0-mini", resume=str(other / "last.pt")
    )
    with pytest.raises(RunFolderError, match=rf"--output-dir {other}, or replace {folder}'s run with --overwrite"):
        train(cfg)
    assert snapshot(folder) == before


def test_overwrite_contradicts_a_resume_of_the_folders_own_run(dataroot, tmp_path, capsys):
    folder = tmp_path / "run"
    before = old_run(folder, "last.pt")
    cfg = TrainConfig(dataroot=str(dataroot), output_dir=str(folder), resume=str(folder / "last.pt"), overwrite=True)
    with pytest.raises(OptionError, match=r"--overwrite contradicts --resume .*last\.pt"):
        train(cfg)
    assert snapshot(folder) == before


def test_overwrite_replaces_the_run_leaving_no_old_rows_and_keeping_foreign_files(dataroot, tmp_path, caplog):
    folder = tmp_path / "run"
    before = old_run(folder, "last.pt", "metrics.jsonl", "training_curves.png", "best.pt", "notes.txt")
    with caplog.at_level(logging.INFO, logger="polarbev.training.run_folder"):
        assert cli.main(train_args(dataroot, folder, "--overwrite")) == 0
    assert load_checkpoint(folder / "last.pt")["step"] == 1
    assert [row["step"] for row in MetricsLog(folder / "metrics.jsonl").rows()] == [1, 1], "a loss and a val row"
    assert (folder / "training_curves.png").read_bytes()[:4] == b"\x89PNG"
    after = snapshot(folder)
    assert {name: after[name] for name in ("best.pt", "notes.txt")} == {n: before[n] for n in ("best.pt", "notes.txt")}
    assert f"kept best.pt in {folder}" in caplog.text
    assert f"replacing the run in {folder}: deleted last.pt, metrics.jsonl, training_curves.png" in caplog.text


def test_an_ablation_row_restarts_over_what_a_killed_attempt_left_and_resumes_its_checkpoint(tmp_path):
    """A row's folder is the ablation's own: without a checkpoint (an attempt killed before its first
    save left a metrics log) the row starts over; with one it resumes, never overwrites."""
    settings = AblationSettings(
        dataroot="/data", version="v1.0-mini", steps=2, minutes=None, batch_size=2, global_batch=None,
        precision="fp32", seed=0, max_val_samples=None,
    )  # fmt: skip
    folder = RunFolder(tmp_path / "polar")
    (run,) = plan_runs(["polar"], preset("tiny"))
    execution = Execution(base="tiny", device="cpu", workers=0, progress=False, retrain=False)
    old_run(folder.path, "metrics.jsonl")
    fresh = train_config(run, folder, settings, execution, 0.0)
    assert fresh.resume is None and fresh.overwrite
    folder.checkpoint.write_text("saved")
    resumed = train_config(run, folder, settings, execution, 0.0)
    assert resumed.resume == str(folder.checkpoint) and not resumed.overwrite
