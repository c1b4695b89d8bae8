"""Checkpoints are written atomically and loaded without running code from the file."""

import pickle

import pytest
import torch

from polarbev.training.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from polarbev.training.sampler import ResumableShardedSampler


def minimal_state() -> dict:
    return {"config": {"model": {}}, "model": {"w": torch.randn(3)}, "step": 7}


def test_round_trip_keeps_tensors_and_step(tmp_path):
    state = minimal_state()
    path = save_checkpoint(tmp_path / "run" / "last.pt", state)
    loaded = load_checkpoint(path)
    assert loaded["step"] == 7
    torch.testing.assert_close(loaded["model"]["w"], state["model"]["w"])
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"], "no temporary file may be left behind"


def test_a_failed_write_leaves_the_previous_checkpoint(tmp_path):
    path = save_checkpoint(tmp_path / "last.pt", minimal_state())
    before = path.read_bytes()
    with pytest.raises((pickle.PicklingError, AttributeError)):
        save_checkpoint(path, {**minimal_state(), "bad": lambda: None})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_truncated_file_is_rejected_by_name(tmp_path):
    path = save_checkpoint(tmp_path / "last.pt", minimal_state())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"truncated\.pt"):
        load_checkpoint(truncated)


def test_foreign_file_is_rejected(tmp_path):
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, foreign)
    with pytest.raises(CheckpointError, match="not a polarbev checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        load_checkpoint(tmp_path / "missing.pt")


class Payload:
    """An object whose unpickling would run code: weights_only loading must refuse it."""

    def __reduce__(self):
        return (print, ("code ran",))


def test_code_in_a_file_is_never_run(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save({"format": "polarbev-checkpoint", "format_version": 1, "payload": Payload()}, path)
    with pytest.raises(CheckpointError, match=r"evil\.pt"):
        load_checkpoint(path)
    assert "code ran" not in capsys.readouterr().out


def test_sampler_shards_cover_the_split_and_resume_mid_epoch():
    shards = [ResumableShardedSampler(10, rank, 3, seed=5) for rank in range(3)]
    for shard in shards:
        shard.set_position(epoch=2)
    seen = [index for shard in shards for index in shard]
    assert len(seen) == 12 and set(seen) == set(range(10)), "padded to equal shares, every sample present"
    full = list(shards[1])
    shards[1].set_position(epoch=2, start=2)
    assert list(shards[1]) == full[2:]
    shards[1].set_position(epoch=3)
    assert list(shards[1]) != full, "a new epoch reshuffles"
