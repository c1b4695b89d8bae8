"""SIGTERM (what Slurm, Kubernetes and spot pre-emption send before killing) behaves as Ctrl-C in
``polarbev train``, ``polarbev ablate`` and ``polarbev demo --train``: the step in flight finishes,
``last.pt`` is saved, the exit status is 128 + the signal (130, 143), and the run resumes bit-exactly."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from test_training import (
    assert_same_weights,
    final_weights,
    losses_by_step,
    tiny_config,
    train_arguments,
    train_command,
    wait_for_logged_steps,
)

import polarbev.training.loop
from polarbev import cli
from polarbev.losses import PolarBEVLoss
from polarbev.ops.testing import fresh_generator
from polarbev.training import Trainer, load_checkpoint, train
from polarbev.training.interrupt import StopRequest, exit_status

pytestmark = pytest.mark.slow

STEPS = 6
SIGNALS = [pytest.param(signal.SIGINT, id="SIGINT"), pytest.param(signal.SIGTERM, id="SIGTERM")]


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scenes of four samples (one train, one val scene), 64 x 36 cameras."""
    from polarbev.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("sigterm") / "synthetic"
    return write_synthetic_dataset(
        root, num_scenes=2, samples_per_scene=4, seed=1, image_size=(64, 36), workers=1, progress=False
    )


@pytest.fixture(scope="module")
def uninterrupted(dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    """The losses by step and the final weights of a run of :data:`STEPS` steps never interrupted."""
    run = tmp_path_factory.mktemp("uninterrupted")
    assert cli.main(train_arguments(dataroot, run, STEPS)) == 0
    return losses_by_step(run), final_weights(run / "last.pt")


def test_both_signals_set_the_stop_request_and_the_handlers_are_restored():
    before = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    with StopRequest() as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
    assert stop.signal == "SIGTERM" and stop.count == 2, "the first signal names the stop"
    assert {number: signal.getsignal(number) for number in before} == before
    assert (exit_status("SIGINT"), exit_status("SIGTERM")) == (130, 143)


def agree_as_rank(rank: int, store: str, received: list[str | None], answers: multiprocessing.Queue) -> None:
    """One of two gloo ranks: :meth:`Trainer.stop_agreed` after steps 1 and 2 (``log_every`` 2), this
    rank having received the signal ``received[rank]`` (None: none)."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    trainer = SimpleNamespace(
        context=SimpleNamespace(distributed=True),
        cfg=SimpleNamespace(log_every=2),
        device=torch.device("cpu"),
        stop=SimpleNamespace(signal=received[rank]),
        stop_signal=None,
        position=SimpleNamespace(step=1),
    )
    agreed = [Trainer.stop_agreed(trainer)]
    trainer.position.step = 2
    agreed.append(Trainer.stop_agreed(trainer))
    answers.put((rank, agreed, trainer.stop_signal))
    dist.destroy_process_group()


@pytest.mark.parametrize("received", [[None, "SIGTERM"], ["SIGINT", "SIGTERM"], [None, None]])
def test_ranks_under_ddp_agree_on_stopping_and_on_the_signal(received, tmp_path):
    """Under ``torchrun`` the ranks stop at the same (log) step with the same exit status: SIGTERM on
    one rank stops all as SIGTERM (the larger signal number wins over SIGINT elsewhere)."""
    context = multiprocessing.get_context("fork")
    answers = context.Queue()
    store = str(tmp_path / "store")
    ranks = [context.Process(target=agree_as_rank, args=(rank, store, received, answers)) for rank in range(2)]
    for process in ranks:
        process.start()
    results = dict((rank, (agreed, name)) for rank, agreed, name in (answers.get(timeout=60) for _ in ranks))
    for process in ranks:
        process.join(timeout=60)
    stopping = any(received)
    expected = ([False, stopping], "SIGTERM" if stopping else None)
    assert results == {0: expected, 1: expected}
    assert [process.exitcode for process in ranks] == [0, 0]


@pytest.mark.parametrize("stop", SIGNALS)
def test_a_signal_to_the_process_group_saves_once_exits_128_plus_it_and_resumes_bit_exact(
    stop, dataroot, uninterrupted, tmp_path
):
    """The signal as a terminal's Ctrl-C or a scheduler sends it: to the whole process group (the
    loader's two workers too) at a random moment of a step, then again while the run finishes the
    step and saves. The run exits with 128 + the signal and a loadable checkpoint; resuming it
    reproduces the run never interrupted, losses and weights bit for bit."""
    expected_losses, expected_weights = uninterrupted
    run = tmp_path / "run"
    generator, seed = fresh_generator()
    delay, second = torch.rand(2, generator=generator).tolist()
    process = subprocess.Popen(
        train_command(dataroot, run, STEPS), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    wait_for_logged_steps(process, run / "metrics.jsonl", 2)
    time.sleep(0.5 * delay)
    os.killpg(process.pid, stop)
    time.sleep(0.2 * second)
    os.killpg(process.pid, stop)
    output = process.communicate(timeout=300)[0].decode()
    context = f"(seed {seed}) output:\n{output}"
    assert process.returncode == 128 + stop, context
    saved = load_checkpoint(run / "last.pt")["step"]
    assert 2 <= saved < STEPS, context
    assert sorted(losses_by_step(run)) == list(range(1, saved + 1)), context
    assert not list(run.glob(".last.pt.*")), "no temporary file may be left"
    assert "Traceback" not in output, context
    assert f"{stop.name}: stopped after step {saved}" in output, context

    assert cli.main(train_arguments(dataroot, run, STEPS, "--resume", str(run / "last.pt"))) == 0
    assert losses_by_step(run) == expected_losses, context
    assert_same_weights(final_weights(run / "last.pt"), expected_weights)


@pytest.fixture
def sigterm_in_the_first_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """A real SIGTERM to this process from inside the first optimiser step's loss."""
    forward = PolarBEVLoss.forward

    def terminated_forward(self, outputs, targets):
        os.kill(os.getpid(), signal.SIGTERM)
        return forward(self, outputs, targets)

    monkeypatch.setattr(PolarBEVLoss, "forward", terminated_forward)


def test_a_signal_during_the_final_validation_stops_the_run_unvalidated(dataroot, tmp_path, monkeypatch):
    """The final validation is cut short and not recorded, so the run is "interrupted" (its caller,
    e.g. the ablation, must not take the run for finished), and resuming validates it."""
    evaluate = polarbev.training.loop.evaluate

    def terminated_evaluate(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(polarbev.training.loop, "evaluate", terminated_evaluate)
    result = train(tiny_config(dataroot, tmp_path / "run", steps=1))
    assert (result["stopped"], result["stop_signal"], result["validation"]) == ("interrupted", "SIGTERM", {})
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 1
    monkeypatch.undo()
    resumed = train(tiny_config(dataroot, tmp_path / "run", steps=1, resume=str(tmp_path / "run" / "last.pt")))
    assert resumed["stopped"] == "finished" and "model/mask" in resumed["validation"]


def test_sigterm_stops_an_ablation_run_resumably_with_143(dataroot, tmp_path, sigterm_in_the_first_step, capsys):
    output = tmp_path / "ablation"
    args = ["ablate", "grid", "--rows", "polar", "--dataroot", str(dataroot), "--output", str(output)]
    status = cli.main([*args, "--base", "tiny", "--steps", "2", "--device", "cpu", "--workers", "0", "--no-progress"])
    assert status == 143
    run = output / "runs" / "polar"
    assert load_checkpoint(run / "last.pt")["step"] == 1 and not (run / "result.json").exists()
    assert "polar: stopped by SIGTERM after step 1; its checkpoint is saved" in capsys.readouterr().err


def test_sigterm_stops_the_demo_training_with_143_and_draws_nothing(tmp_path, sigterm_in_the_first_step, capsys):
    figure = tmp_path / "demo.png"
    args = ["demo", "--train", "--steps", "3", "--cache-dir", str(tmp_path / "cache"), "--output", str(figure)]
    assert cli.main([*args, "--scenes", "2", "--samples-per-scene", "2", "--device", "cpu", "--workers", "1"]) == 143
    err = capsys.readouterr().err
    assert "polarbev demo: training stopped by SIGTERM after step 1 of 3; its checkpoint is " in err
    checkpoint = Path(err.split("its checkpoint is ")[1].split(";")[0])
    assert load_checkpoint(checkpoint)["step"] == 1
    assert not figure.exists()
