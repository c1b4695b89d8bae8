"""Known-answer tests of polarbev.postprocess."""

from __future__ import annotations

import torch

from polarbev.postprocess import find_instance_centres, predict_instances


def gaussian_centerness(shape: tuple[int, int], centres: list[tuple[int, int]], sigma: float = 3.0) -> torch.Tensor:
    """(1, 1, X, Y) max over centres of exp(-d^2 / sigma^2)."""
    grid_x, grid_y = torch.meshgrid(torch.arange(shape[0]), torch.arange(shape[1]), indexing="ij")
    maps = [torch.exp(-((grid_x - cx) ** 2 + (grid_y - cy) ** 2) / sigma**2) for cx, cy in centres]
    return torch.stack(maps).amax(dim=0)[None, None].float()


def two_blob_scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Logits (1, 2, 16, 16), centerness, exact offsets and the blob ids (1, 16, 16)."""
    blobs = torch.zeros(1, 16, 16, dtype=torch.int64)
    blobs[0, 2:6, 2:7] = 1
    blobs[0, 9:14, 8:12] = 2
    centres = {1: (3.5, 4.0), 2: (11.0, 9.5)}
    grid_x, grid_y = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    offset = torch.zeros(1, 2, 16, 16)
    for blob_id, (cx, cy) in centres.items():
        inside = blobs[0] == blob_id
        offset[0, 0][inside] = (cx - grid_x)[inside]
        offset[0, 1][inside] = (cy - grid_y)[inside]
    logits = torch.stack([(blobs == 0).float(), (blobs > 0).float()], dim=1)
    centerness = gaussian_centerness((16, 16), [(3, 4), (11, 9)])
    return logits, centerness, offset, blobs


def test_two_separated_blobs_give_two_instances() -> None:
    logits, centerness, offset, blobs = two_blob_scene()
    instances = predict_instances(logits, centerness, offset)
    assert instances.dtype == torch.int64 and instances.shape == blobs.shape
    assert (instances[blobs == 0] == 0).all()
    first, second = instances[blobs == 1].unique(), instances[blobs == 2].unique()
    assert first.numel() == 1 and second.numel() == 1
    assert first.item() != second.item() and first.item() > 0 and second.item() > 0


def test_votes_decide_membership_not_proximity() -> None:
    # Every foreground pixel votes for the second blob's centre, so all join one instance.
    logits, centerness, offset, blobs = two_blob_scene()
    grid_x, grid_y = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    offset = torch.stack([11.0 - grid_x, 9.0 - grid_y])[None]
    instances = predict_instances(logits, centerness, offset)
    assert instances[blobs > 0].unique().numel() == 1


def test_nms_keeps_one_peak_per_blob() -> None:
    _, centerness, _, _ = two_blob_scene()
    centres, valid = find_instance_centres(centerness)
    assert valid.sum().item() == 2
    assert {tuple(c) for c in centres[0][valid[0]].long().tolist()} == {(3, 4), (11, 9)}


def test_threshold_excludes_weak_peaks() -> None:
    centerness = gaussian_centerness((8, 8), [(4, 4)]) * 0.09  # peak below the 0.1 threshold
    _, valid = find_instance_centres(centerness)
    assert not valid.any()
    logits = torch.zeros(1, 2, 8, 8)
    logits[:, 1] = 1.0
    assert (predict_instances(logits, centerness, torch.zeros(1, 2, 8, 8)) == 0).all()


def test_at_most_100_centres_highest_first() -> None:
    # 15 x 15 = 225 isolated peaks on even cells, distinct heights.
    centerness = torch.zeros(1, 1, 30, 30)
    heights = torch.linspace(0.2, 1.0, 225).view(15, 15)
    centerness[0, 0, ::2, ::2] = heights
    centres, valid = find_instance_centres(centerness)
    assert valid.sum().item() == 100
    picked = centerness[0, 0, centres[0, :, 0].long(), centres[0, :, 1].long()]
    assert torch.equal(picked, heights.flatten().sort(descending=True).values[:100])


def test_batch_samples_are_independent() -> None:
    logits, centerness, offset, _ = two_blob_scene()
    empty_logits = torch.stack([torch.ones(16, 16), torch.zeros(16, 16)])[None]
    batch = predict_instances(
        torch.cat([logits, empty_logits]), torch.cat([centerness, centerness]), torch.cat([offset, offset])
    )
    assert torch.equal(batch[0], predict_instances(logits, centerness, offset)[0])
    assert (batch[1] == 0).all()
