"""Saving survives a full disk: a write that fails for want of space part-way through leaves the
previous file intact and no temporary file, and says in one line that the disk is full and where;
training stops with exit status 2 and stays resumable from its previous ``last.pt``."""

from __future__ import annotations

import errno
import io
import json
import re
from collections.abc import Callable
from pathlib import Path

import matplotlib.pyplot as plt
import pytest
import torch

import polarbev.atomic
from polarbev import cli
from polarbev.atomic import atomic_append_text, atomic_write, atomic_write_text
from polarbev.errors import DiskFullError
from polarbev.training import load_checkpoint, save_checkpoint
from polarbev.training.metrics_log import MetricsLog
from polarbev.viz import save_figure


class FillingFile(io.FileIO):
    """A file on a disk with ``room`` bytes left: writes past them store what fits, then fail with ``code``."""

    def __init__(self, file: int | str | Path, mode: str, room: int, code: int) -> None:
        super().__init__(file, mode)
        self.room, self.code = room, code

    def write(self, data) -> int:
        data = memoryview(data).cast("B")
        if len(data) <= self.room:
            self.room -= len(data)
            return super().write(data)
        if self.room:
            super().write(data[: self.room])
            self.room = 0
        raise OSError(self.code, "simulated: " + ("No space left on device" if self.code == errno.ENOSPC else "quota"))


def fill_disk(
    monkeypatch: pytest.MonkeyPatch, room: int, code: int = errno.ENOSPC, mode: str = "wb", after: int = 0
) -> None:
    """The files that :mod:`polarbev.atomic` opens in ``mode`` (``"wb"``: new files, ``"ab"``: appends),
    from the ``after + 1``-th on, have ``room`` bytes of space (:class:`FillingFile`)."""
    opened = iter(range(1, 10**6))

    def filling_open(file, opening="r", buffering=-1, **kwargs):
        if opening != mode or next(opened) <= after:
            return open(file, opening, buffering, **kwargs)
        raw = FillingFile(file, opening.replace("b", ""), room, code)
        return raw if buffering == 0 else io.BufferedWriter(raw)

    monkeypatch.setattr(polarbev.atomic, "open", filling_open, raising=False)


def figure_writer(path: Path) -> Path:
    figure = plt.figure(figsize=(2, 2))
    figure.gca().plot([0, 1], [1, 0])
    return save_figure(figure, path)


WRITERS: dict[str, Callable[[Path], object]] = {
    "text": lambda path: atomic_write_text(path, json.dumps({"rows": list(range(5000))})),
    "checkpoint": lambda path: save_checkpoint(path, {"model": {"weight": torch.randn(20_000)}, "step": 3}),
    "figure": figure_writer,
}
"""The kinds of atomic writers of the package: text (results, reports, benchmarks, markers), torch.save
(checkpoints, which reports the failed write as a RuntimeError), matplotlib (figures)."""


def assert_disk_full(error: DiskFullError, path: Path, code: int) -> None:
    message = str(error)
    assert "\n" not in message and error.errno == code and isinstance(error, OSError)
    assert message.startswith(f"disk full: writing {path} failed (simulated: ")
    assert re.search(r"\d+(\.\d)? (GiB|MiB|KiB|bytes) free on its file system", message), message


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT], ids=["ENOSPC", "EDQUOT"])
@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_write_failing_part_way_keeps_the_previous_file_and_leaves_no_temporary(kind, code, tmp_path, monkeypatch):
    path = tmp_path / "saved.bin"
    path.write_bytes(b"the previous file")
    fill_disk(monkeypatch, room=1000, code=code)
    with pytest.raises(DiskFullError) as caught:
        WRITERS[kind](path)
    assert_disk_full(caught.value, path, code)
    assert str(caught.value).endswith("the previous saved.bin is intact")
    assert path.read_bytes() == b"the previous file"
    assert sorted(tmp_path.iterdir()) == [path], "the temporary file must be removed"
    monkeypatch.undo()
    WRITERS[kind](path)  # space again: the same write succeeds
    assert path.stat().st_size > 1000


@pytest.mark.parametrize("stage", ["fsync", "replace"])
def test_a_full_disk_reported_by_fsync_or_rename_is_a_disk_full_error_too(stage, tmp_path, monkeypatch):
    path = tmp_path / "result.json"

    def no_space(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(polarbev.atomic.os, stage, no_space)
    with pytest.raises(DiskFullError, match=r"; no result\.json was written$"):
        atomic_write_text(path, "{}")
    assert list(tmp_path.iterdir()) == []


def test_other_write_errors_stay_what_they_are_and_leave_no_temporary(tmp_path):
    def broken(file):
        file.write(b"half")
        raise OSError(errno.EIO, "Input/output error")

    with pytest.raises(OSError) as caught:
        atomic_write(tmp_path / "saved", broken)
    assert not isinstance(caught.value, DiskFullError) and caught.value.errno == errno.EIO
    assert list(tmp_path.iterdir()) == []


def test_an_append_failing_part_way_leaves_the_log_as_it_was(tmp_path, monkeypatch):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    log.write({"step": 1, "total": 1.0})
    before = log.path.read_bytes()
    fill_disk(monkeypatch, room=5, mode="ab")
    with pytest.raises(DiskFullError, match=r"; metrics\.jsonl is as it was before$") as caught:
        log.write({"step": 2, "total": 0.5})
    assert_disk_full(caught.value, log.path, errno.ENOSPC)
    assert log.path.read_bytes() == before, "no partial line may be left for the next row to join"
    monkeypatch.undo()
    atomic_append_text(log.path, json.dumps({"step": 2, "total": 0.5}) + "\n")
    assert [row["step"] for row in log.rows()] == [1, 2]


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scenes of two samples (one train, one val scene), 64 x 36 cameras."""
    from polarbev.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("full-disk") / "synthetic"
    return write_synthetic_dataset(
        root, num_scenes=2, samples_per_scene=2, seed=1, image_size=(64, 36), workers=1, progress=False
    )


def test_a_full_disk_while_saving_stops_training_in_one_line_and_the_run_resumes(
    dataroot, tmp_path, monkeypatch, capsys
):
    """The checkpoint of step 1 is written, the one of step 2 hits a full disk part-way: exit 2, one
    line naming the file and the way on, the step-1 checkpoint intact; with space again the run resumes."""
    run = tmp_path / "run"
    args = ["train", "--dataroot", str(dataroot), "--version", "v1.0-mini", "--output-dir", str(run)]
    args += ["--preset", "tiny", "--steps", "2", "--batch-size", "2", "--global-batch", "0", "--workers", "0"]
    args += ["--checkpoint-every", "1", "--log-every", "1", "--val-every", "1000", "--max-val-samples", "2"]
    args.append("--no-progress")
    fill_disk(monkeypatch, room=4096, after=1)  # last.pt of step 1 is written, the one of step 2 is not
    assert cli.main(args) == cli.ERROR_STATUS
    monkeypatch.undo()
    err = capsys.readouterr().err
    checkpoint = run / "last.pt"
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"polarbev train: error: disk full: writing {checkpoint} failed (simulated: "), err
    assert err.rstrip().endswith(
        f"the previous last.pt is intact; training stopped after step 2: continue from the checkpoint saved "
        f"before with --resume {checkpoint} once space is freed"
    ), err
    assert load_checkpoint(checkpoint)["step"] == 1
    assert sorted(path.name for path in run.iterdir() if path.name.startswith(".last.pt")) == []

    assert cli.main([*args, "--resume", str(checkpoint)]) == 0
    assert load_checkpoint(checkpoint)["step"] == 2
    assert [row["step"] for row in MetricsLog(run / "metrics.jsonl").rows() if "total" in row] == [1, 2]
