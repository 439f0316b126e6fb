"""The stacked hourglass: shapes, initial output, the MPII (bearpaw) weight layout."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from models.hourglass import StackedHourglass, build_model
from models.pretrained import map_bearpaw_key
from utils.builders import load_pretrained_file
from utils.checkpoint import CheckpointError


@pytest.mark.parametrize("stacks", [1, 2, 3])
@pytest.mark.parametrize("size", [(64, 64), (67, 93), (95, 71)])
def test_output_shapes(stacks, size, device):
    m = StackedHourglass(in_channels=3, stacks=stacks, features=16).eval().to(device)
    with torch.no_grad():
        out = m(torch.rand(2, 3, *size, device=device))
    assert len(out) == stacks
    assert all(o.shape == (2, 1, *size) and o.device.type == device.type for o in out)


@pytest.mark.parametrize("joints", [1, 16])
def test_last_only_is_the_last_stack_exactly(joints, device):
    torch.manual_seed(0)
    m = StackedHourglass(in_channels=3, stacks=2, features=16, joints=joints).eval().to(device)
    x = torch.rand(2, 3, 67, 93, device=device)
    with torch.no_grad():
        full, last = m(x), m(x, last_only=True)
    assert len(full) == 2 and len(last) == 1
    assert torch.equal(last[0], full[-1])


def test_in_place_activations_keep_gradients_exact():
    """The in-place ReLUs and additions must not change what backward computes."""
    torch.manual_seed(0)
    m = StackedHourglass(in_channels=3, stacks=2, features=16).train()
    x = torch.rand(2, 3, 64, 64, requires_grad=True)
    sum(o.square().mean() for o in m(x)).backward()
    g = x.grad.clone()
    # the same weights run again with the in-place ReLU and add_ swapped for out-of-place ones
    import torch.nn.functional as F

    def relu_copy(t, inplace=False):
        return torch.relu(t)
    orig_relu = F.relu
    orig_add = torch.Tensor.add_
    try:
        F.relu = relu_copy
        torch.Tensor.add_ = lambda self, other: self + other
        x2 = x.detach().clone().requires_grad_(True)
        sum(o.square().mean() for o in m(x2)).backward()
    finally:
        F.relu = orig_relu
        torch.Tensor.add_ = orig_add
    assert torch.allclose(x2.grad, g, rtol=1e-5, atol=1e-7)


def test_conv_mode_takes_one_channel():
    m = build_model({"channels": "conv", "depth": True, "stacks": 2, "blocks": 1, "features": 16, "joints": 1}, 1)
    assert m.lift is not None and m.lift.in_channels == 1
    with torch.no_grad():
        assert m.eval()(torch.rand(1, 1, 64, 64))[-1].shape == (1, 1, 64, 64)


def test_initial_heatmap_near_zero():
    torch.manual_seed(0)
    m = StackedHourglass(features=32).eval()
    with torch.no_grad():
        out = m(torch.rand(2, 3, 96, 96))
    assert all(o.abs().mean() < 0.05 for o in out)


# --- a state dict in bearpaw/pytorch-pose's HourglassNet layout, built here -------------------
class _BpBottleneck(nn.Module):
    def __init__(self, cin: int, planes: int):
        super().__init__()
        self.bn1, self.conv1 = nn.BatchNorm2d(cin), nn.Conv2d(cin, planes, 1)
        self.bn2, self.conv2 = nn.BatchNorm2d(planes), nn.Conv2d(planes, planes, 3, padding=1)
        self.bn3, self.conv3 = nn.BatchNorm2d(planes), nn.Conv2d(planes, planes * 2, 1)
        if cin != planes * 2:
            self.downsample = nn.Sequential(nn.Conv2d(cin, planes * 2, 1))


def _bp_state(num_stacks: int = 2, joints: int = 16) -> dict:
    """Keys and shapes of bearpaw's hg_s2_b1 (features 256, 1 block), prefixed ``module.``."""
    net = nn.Module()
    net.conv1, net.bn1 = nn.Conv2d(3, 64, 7, 2, 3), nn.BatchNorm2d(64)
    net.layer1 = nn.Sequential(_BpBottleneck(64, 64))
    net.layer2 = nn.Sequential(_BpBottleneck(128, 128))
    net.layer3 = nn.Sequential(_BpBottleneck(256, 128))
    hgs, res, fc, score, fc_, score_ = [], [], [], [], [], []
    for i in range(num_stacks):
        hg = nn.Module()
        levels = []
        for level in range(4):
            branches = [nn.Sequential(_BpBottleneck(256, 128)) for _ in range(4 if level == 0 else 3)]
            levels.append(nn.ModuleList(branches))
        hg.hg = nn.ModuleList(levels)
        hgs.append(hg)
        res.append(nn.Sequential(_BpBottleneck(256, 128)))
        fc.append(nn.Sequential(nn.Conv2d(256, 256, 1), nn.BatchNorm2d(256), nn.ReLU()))
        score.append(nn.Conv2d(256, joints, 1))
        if i < num_stacks - 1:
            fc_.append(nn.Conv2d(256, 256, 1))
            score_.append(nn.Conv2d(joints, 256, 1))
    net.hg, net.res, net.fc = nn.ModuleList(hgs), nn.ModuleList(res), nn.ModuleList(fc)
    net.score, net.fc_, net.score_ = nn.ModuleList(score), nn.ModuleList(fc_), nn.ModuleList(score_)
    torch.manual_seed(1)
    for p in net.parameters():
        nn.init.uniform_(p, -0.1, 0.1)
    return {f"module.{k}": v for k, v in net.state_dict().items()}


def test_load_bearpaw_layout(tmp_path):
    state = _bp_state()
    path = tmp_path / "hg_s2_b1.pth.tar"
    torch.save({"epoch": 100, "arch": "hg", "state_dict": state}, path)
    m = StackedHourglass(stacks=2, features=256, joints=16)
    missing = load_pretrained_file(m, str(path))
    own = m.state_dict()
    # every tensor of the MPII layout landed at its place
    for k, v in state.items():
        name = map_bearpaw_key(k)
        assert name in own, k
        assert torch.equal(own[name], v), k
    # only the new 16 -> 1 corner head is left at initialisation
    assert sorted(missing) == ["to_corner.bias", "to_corner.weight"]
    with torch.no_grad():
        assert m.eval()(torch.rand(1, 3, 64, 64))[-1].shape == (1, 1, 64, 64)


def test_pretrained_needs_matching_model(tmp_path):
    path = tmp_path / "mpii.pth"
    torch.save({"state_dict": _bp_state()}, path)
    with pytest.raises(CheckpointError, match="--features 256 --joints 16"):
        load_pretrained_file(StackedHourglass(stacks=2, features=256, joints=1), str(path))


def test_key_mapping_examples():
    assert map_bearpaw_key("module.hg.0.hg.3.1.0.conv2.weight") == "stacks.0.hourglass.down.0.conv2.weight"
    assert map_bearpaw_key("module.hg.1.hg.0.3.0.bn1.bias") == "stacks.1.hourglass.inner.inner.inner.inner.0.bn1.bias"
    assert map_bearpaw_key("layer2.0.downsample.0.weight") == "stem_res2.0.skip.weight"
    assert map_bearpaw_key("score_.0.weight") == "stacks.0.remap_score.weight"
