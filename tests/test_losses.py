"""Known-answer tests of polarbev.losses."""

from __future__ import annotations

import math

import pytest
import torch

from polarbev.losses import IGNORE_INDEX, LossConfig, PolarBEVLoss, centerness_mse, offset_l1, topk_cross_entropy

WEIGHTS = torch.tensor([1.0, 2.0])


def brute_force_topk_ce(logits: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, ratio: float) -> float:
    """Per-pixel Python reference: weighted NLL, drop ignored, mean of the hardest floor(ratio * n) per sample."""
    per_sample = []
    for b in range(logits.shape[0]):
        losses = []
        for i in range(logits.shape[2]):
            for j in range(logits.shape[3]):
                label = int(target[b, i, j])
                if label == IGNORE_INDEX:
                    continue
                column = logits[b, :, i, j].double()
                log_prob = column[label] - torch.logsumexp(column, dim=0)
                losses.append(-float(weights[label]) * float(log_prob))
        if losses:
            k = max(1, math.floor(ratio * len(losses)))
            per_sample.append(sum(sorted(losses, reverse=True)[:k]) / k)
    return sum(per_sample) / len(per_sample)


def make_outputs_targets(seed: int = 0, shape: tuple[int, int, int] = (2, 6, 7)) -> tuple[dict, dict]:
    generator = torch.Generator().manual_seed(seed)
    b, x, y = shape
    outputs = {
        "segmentation": torch.randn(b, 2, x, y, generator=generator, requires_grad=True),
        "centerness": torch.rand(b, 1, x, y, generator=generator, requires_grad=True),
        "offset": torch.randn(b, 2, x, y, generator=generator, requires_grad=True),
        "auxiliary": [],
    }
    offset_target = torch.randn(b, 2, x, y, generator=generator)
    offset_target[:, :, : x // 2] = IGNORE_INDEX
    targets = {
        "segmentation": torch.randint(0, 2, (b, x, y), generator=generator),
        "centerness": torch.rand(b, 1, x, y, generator=generator),
        "offset": offset_target,
    }
    return outputs, targets


@pytest.mark.parametrize("ratio", [0.25, 0.5, 1.0])
def test_topk_ce_matches_brute_force_with_ignored_pixels(ratio: float) -> None:
    generator = torch.Generator().manual_seed(1)
    logits = torch.randn(3, 2, 5, 6, generator=generator) * 3
    target = torch.randint(0, 2, (3, 5, 6), generator=generator)
    target[0, :2] = IGNORE_INDEX  # fewer valid pixels in sample 0, so a different k
    target[2] = IGNORE_INDEX  # a sample without any valid pixel is left out of the mean
    expected = brute_force_topk_ce(logits, target, WEIGHTS, ratio)
    assert topk_cross_entropy(logits, target, WEIGHTS, ratio).item() == pytest.approx(expected, rel=1e-5)


def test_topk_ce_counts_k_among_valid_pixels_only() -> None:
    # 4 pixels, 2 ignored, ratio 0.5: k = 1 of the 2 valid ones (FIERY's k over all pixels would be 2).
    logits = torch.tensor([[[[0.0, 0.0, 0.0, 0.0]], [[0.0, 2.0, 0.0, 0.0]]]])
    target = torch.tensor([[[1, 0, IGNORE_INDEX, IGNORE_INDEX]]])
    # Pixel 0 (vehicle, weight 2): 2 log 2 = 1.386; pixel 1 (background vs logit 2): log(1 + e^2) = 2.127.
    hardest = math.log1p(math.exp(2.0))
    assert topk_cross_entropy(logits, target, WEIGHTS, 0.5).item() == pytest.approx(hardest, rel=1e-6)


def test_topk_ce_all_ignored_is_zero_with_gradient() -> None:
    logits = torch.randn(2, 2, 3, 3, requires_grad=True)
    target = torch.full((2, 3, 3), IGNORE_INDEX)
    loss = topk_cross_entropy(logits, target, WEIGHTS, 0.25)
    loss.backward()
    assert loss.item() == 0.0
    assert torch.isfinite(logits.grad).all()


def test_centerness_mse_over_all_pixels() -> None:
    prediction = torch.zeros(1, 1, 2, 2)
    target = torch.tensor([[[[1.0, 0.0], [0.5, 0.0]]]])
    assert centerness_mse(prediction, target).item() == pytest.approx((1.0 + 0.25) / 4)


def test_offset_l1_ignores_255() -> None:
    prediction = torch.zeros(1, 2, 2, 2)
    target = torch.full((1, 2, 2, 2), float(IGNORE_INDEX))
    target[0, :, 0, 0] = torch.tensor([1.0, -2.0])
    target[0, :, 1, 1] = torch.tensor([3.0, 0.0])
    assert offset_l1(prediction, target).item() == pytest.approx((1 + 2 + 3 + 0) / 4)


def test_offset_l1_empty_mask_is_zero_without_nan() -> None:
    prediction = torch.randn(2, 2, 4, 4, requires_grad=True)
    target = torch.full((2, 2, 4, 4), float(IGNORE_INDEX))
    loss = offset_l1(prediction, target)
    loss.backward()
    assert loss.item() == 0.0
    assert torch.isfinite(prediction.grad).all()


def test_uncertainty_formula_with_set_weights() -> None:
    outputs, targets = make_outputs_targets()
    criterion = PolarBEVLoss()
    w_s, w_c, w_o = 0.3, -0.2, 0.5
    with torch.no_grad():
        criterion.w_s.fill_(w_s)
        criterion.w_c.fill_(w_c)
        criterion.w_o.fill_(w_o)
    total, parts = criterion(outputs, targets)
    s = topk_cross_entropy(outputs["segmentation"], targets["segmentation"], WEIGHTS, 0.25).item()
    c = centerness_mse(outputs["centerness"], targets["centerness"]).item()
    o = offset_l1(outputs["offset"], targets["offset"]).item()
    expected = math.exp(-w_s) * s + 0.5 * math.exp(-w_c) * c + 0.5 * math.exp(-w_o) * o + 0.5 * (w_s + w_c + w_o)
    assert total.item() == pytest.approx(expected, rel=1e-6)
    assert parts["segmentation"].item() == pytest.approx(s)
    assert parts["offset"].item() == pytest.approx(o)
    assert parts["w_c"].item() == pytest.approx(w_c)
    assert not parts["total"].requires_grad


def test_gradient_flows_to_task_weights() -> None:
    outputs, targets = make_outputs_targets()
    criterion = PolarBEVLoss()
    total, parts = criterion(outputs, targets)
    total.backward()
    # At w = 0: dL/dw_s = 0.5 - S, dL/dw_c = 0.5 - C / 2, dL/dw_o = 0.5 - O / 2.
    assert criterion.w_s.grad.item() == pytest.approx(0.5 - parts["segmentation"].item(), rel=1e-5)
    assert criterion.w_c.grad.item() == pytest.approx(0.5 - 0.5 * parts["centerness"].item(), rel=1e-5)
    assert criterion.w_o.grad.item() == pytest.approx(0.5 - 0.5 * parts["offset"].item(), rel=1e-5)
    assert outputs["segmentation"].grad.abs().sum() > 0


def test_auxiliary_terms_weighted_half_inside_each_task() -> None:
    outputs, targets = make_outputs_targets()
    base, base_parts = PolarBEVLoss()(outputs, targets)
    main = {name: outputs[name] for name in ("segmentation", "centerness", "offset")}
    outputs["auxiliary"] = [main, main]
    total, parts = PolarBEVLoss()(outputs, targets)
    s, c, o = (base_parts[name].item() for name in ("segmentation", "centerness", "offset"))
    for name, value in (("segmentation", s), ("centerness", c), ("offset", o)):
        assert parts[f"{name}_aux"].item() == pytest.approx(0.5 * 2 * value)
    # at w = 0: S + C / 2 + O / 2 grows by the two copies at half weight each
    assert total.item() == pytest.approx(base.item() + s + 0.5 * c + 0.5 * o, rel=1e-6)


def test_without_uncertainty_weights_are_fixed() -> None:
    outputs, targets = make_outputs_targets()
    criterion = PolarBEVLoss(LossConfig(use_uncertainty=False))
    assert not list(criterion.parameters())
    total, parts = criterion(outputs, targets)
    expected = parts["segmentation"] + 0.5 * parts["centerness"] + 0.5 * parts["offset"]
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)


def test_low_precision_outputs_are_computed_in_fp32() -> None:
    outputs, targets = make_outputs_targets()
    half = {key: value.detach().bfloat16() for key, value in outputs.items() if key != "auxiliary"}
    reference = {key: value.float() for key, value in half.items()}
    total, _ = PolarBEVLoss()(half, targets)
    expected, _ = PolarBEVLoss()(reference, targets)
    assert total.dtype == torch.float32
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)


def test_invalid_config_rejected() -> None:
    with pytest.raises(ValueError, match="top_k_ratio"):
        LossConfig(top_k_ratio=0.0)
