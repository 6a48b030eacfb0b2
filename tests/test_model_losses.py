"""hnr_losses: values on hand-built inputs, masks, no NaN on zero vectors."""

import pytest
import torch

from hnr_taichi.model import HNRConfig, hnr_losses

CFG = HNRConfig.small(alpha=1.0, beta=0.5, gamma=2.0, depth_weight=1.0)


def test_identical_predictions_give_zero():
    g = torch.Generator().manual_seed(0)
    r = torch.randn(2, 7, 7, 512, generator=g)
    v = torch.randn(2, 512, generator=g)
    out = hnr_losses(CFG, pred_regions=r, target_regions=r, pred_views=v, target_views=v)
    torch.testing.assert_close(out["total"], torch.tensor(0.0), atol=1e-5, rtol=0)


def test_region_loss_sums_over_supervised_regions_and_averages_views():
    pred = torch.zeros(2, 4, 3)
    pred[..., 0] = 1.0
    target = -pred  # cos = -1: each region costs 2
    mask = torch.zeros(2, 4, dtype=torch.bool)
    mask[0, :3] = True  # 3 regions in view 0
    mask[1, :1] = True  # 1 region in view 1
    out = hnr_losses(CFG, pred_regions=pred, target_regions=target, region_mask=mask)
    torch.testing.assert_close(out["region"], torch.tensor((3 * 2.0 + 1 * 2.0) / 2))
    torch.testing.assert_close(out["total"], CFG.beta * out["region"])


def test_view_rgb_depth_terms_and_total():
    pv = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    tv = torch.tensor([[0.0, 1.0], [0.0, 1.0]])  # cos 0 and 1 -> mean(1 - cos) = 0.5
    rgb = torch.full((1, 2, 2, 3), 0.5)
    depth = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target_depth = torch.tensor([[2.0, 0.0], [3.0, float("nan")]])  # 0 and NaN unsupervised
    out = hnr_losses(
        CFG,
        pred_views=pv,
        target_views=tv,
        pred_rgb=rgb,
        target_rgb=torch.zeros_like(rgb),
        pred_depth=depth,
        target_depth=target_depth,
    )
    torch.testing.assert_close(out["view"], torch.tensor(0.5))
    torch.testing.assert_close(out["rgb"], torch.tensor(0.25))
    torch.testing.assert_close(out["depth"], torch.tensor(0.5))  # |1-2| and |3-3|
    torch.testing.assert_close(out["total"], torch.tensor(0.75 * 1.0 + 0.5 * 2.0))


def test_zero_vectors_do_not_give_nan():
    z = torch.zeros(3, 49, 512, requires_grad=True)
    out = hnr_losses(CFG, pred_regions=z, target_regions=torch.randn(3, 49, 512))
    out["total"].backward()
    assert torch.isfinite(out["total"]) and torch.isfinite(z.grad).all()


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="target_views"):
        hnr_losses(CFG, pred_views=torch.zeros(2, 4), target_views=torch.zeros(3, 4))
    with pytest.raises(ValueError, match="target_regions"):
        hnr_losses(CFG, pred_regions=torch.zeros(2, 4))
    with pytest.raises(ValueError, match="region_mask"):
        hnr_losses(
            CFG,
            pred_regions=torch.zeros(2, 4, 8),
            target_regions=torch.zeros(2, 4, 8),
            region_mask=torch.ones(2, 5, dtype=torch.bool),
        )
    with pytest.raises(TypeError, match="cfg"):
        hnr_losses(None)
