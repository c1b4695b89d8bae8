"""The README's first snippet, run as written, is an inference call: repeatable, and it leaves the
model's state (BatchNorm statistics) untouched."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def first_python_block() -> str:
    match = re.search(r"```python\n(.*?)```", README.read_text(), re.DOTALL)
    assert match, "README.md holds no python code block"
    return match.group(1)


def test_first_snippet_runs_in_inference_mode_and_repeats():
    torch.manual_seed(0)
    scope: dict = {}
    exec(compile(first_python_block(), str(README), "exec"), scope)
    model, images, lidar2img, first = scope["model"], scope["images"], scope["lidar2img"], scope["out"]
    assert not model.training, "the snippet must put the model in eval mode"
    state = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    with torch.inference_mode():
        second = model(images, lidar2img)
    assert torch.equal(first["segmentation"], second["segmentation"])
    changed = [name for name, tensor in model.state_dict().items() if not torch.equal(tensor, state[name])]
    assert not changed, f"a second call changed {changed[:3]}"
    assert not first["auxiliary"], "eval mode runs no deep-supervision heads"
