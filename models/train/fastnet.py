"""A training-time forward of the paper actor that is numerically the same function as
`tools/actor.py`'s `Actor` (same parameters), written for CPU speed: conv as unfold + matmul
(PyTorch's CPU conv is slow with 1-8 channels), max-pool as reshape + amax (ceil mode by
padding with -inf). The export always goes through `Actor`, so the shipped graph is the
paper's; `test_fastnet_matches_actor` checks the two agree."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def _conv3x3(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    n, c, h, wd = x.shape
    cols = F.unfold(x, 3, padding=1)  # [n, c*9, h*w]
    out = torch.matmul(w.reshape(w.shape[0], -1), cols) + b[:, None]
    return out.reshape(n, w.shape[0], h, wd)


def _pool2_ceil(x: torch.Tensor) -> torch.Tensor:
    n, c, h, w = x.shape
    ph, pw = h % 2, w % 2
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), value=float("-inf"))
        h, w = h + ph, w + pw
    return x.reshape(n, c, h // 2, 2, w // 2, 2).amax(dim=(3, 5))


def cnn_features(cnn, depth: torch.Tensor) -> torch.Tensor:
    x = depth
    for blk in (cnn.block1, cnn.block2, cnn.block3):
        x = _pool2_ceil(torch.relu(_conv3x3(x, blk.conv.weight, blk.conv.bias)))
    return x.mean(dim=(2, 3))


def actor_forward(actor, depth: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    return actor.head(torch.cat([cnn_features(actor.cnn, depth), state], dim=1))
