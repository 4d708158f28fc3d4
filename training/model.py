"""PIXOR (Yang et al. 2018) with variance heads (Feng et al. 2019): a one-stage BEV detector.

Backbone: a full-resolution conv block and four residual bottleneck stages (1/2 ... 1/16), a top-down
path with lateral connections back to 1/4, a shared header and three heads: score logit, six regressor
means and six log-variances. A width multiplier scales every layer.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class ModelConfig:
    in_channels: int
    width: float = 0.5
    blocks: tuple[int, int, int, int] = (3, 6, 6, 3)
    header_channels: int = 96
    prior: float = 0.01  # initial score, so focal loss starts stable

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blocks"] = list(self.blocks)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(**{**d, "blocks": tuple(d.get("blocks", (3, 6, 6, 3)))})


def _c(n: float) -> int:
    return max(8, int(round(n / 8)) * 8)


def conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.body = nn.Sequential(
            conv_bn(cin, planes, 1),
            conv_bn(planes, planes, 3, stride),
            nn.Conv2d(planes, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.short = (
            nn.Identity()
            if stride == 1 and cin == cout
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.short(x))


def _stage(cin: int, planes: int, n: int) -> tuple[nn.Sequential, int]:
    layers = [Bottleneck(cin, planes, 2)]
    layers += [Bottleneck(planes * 4, planes) for _ in range(n - 1)]
    return nn.Sequential(*layers), planes * 4


class PIXOR(nn.Module):
    """Input ``(B, C, nx, ny)``; outputs at 1/4 resolution: score logit (B, 1, ..),
    normalised means (B, 6, ..) and log-variances of the normalised targets (B, 6, ..)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        c1 = _c(32 * w)
        self.block1 = nn.Sequential(conv_bn(cfg.in_channels, c1), conv_bn(c1, c1))
        self.block2, c2 = _stage(c1, _c(24 * w), cfg.blocks[0])
        self.block3, c3 = _stage(c2, _c(48 * w), cfg.blocks[1])
        self.block4, c4 = _stage(c3, _c(64 * w), cfg.blocks[2])
        self.block5, c5 = _stage(c4, _c(96 * w), cfg.blocks[3])
        u1, u2 = _c(196 * w), _c(128 * w)
        self.lat5 = nn.Conv2d(c5, u1, 1)
        self.lat4 = nn.Conv2d(c4, u1, 1)
        self.up1 = nn.ConvTranspose2d(u1, u2, 3, 2, 1, output_padding=1)
        self.lat3 = nn.Conv2d(c3, u2, 1)
        hc = _c(cfg.header_channels * w)
        self.header = nn.Sequential(conv_bn(u2, hc), conv_bn(hc, hc), conv_bn(hc, hc), conv_bn(hc, hc))
        self.score = nn.Conv2d(hc, 1, 3, 1, 1)
        self.reg = nn.Conv2d(hc, 6, 3, 1, 1)
        self.logvar = nn.Conv2d(hc, 6, 3, 1, 1)
        self.up0 = nn.ConvTranspose2d(u1, u1, 3, 2, 1, output_padding=1)
        nn.init.constant_(self.score.bias, float(torch.logit(torch.tensor(cfg.prior))))
        nn.init.zeros_(self.logvar.weight)
        nn.init.zeros_(self.logvar.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.block1(x)
        x2 = self.block2(x)
        x3 = self.block3(x2)
        x4 = self.block4(x3)
        x5 = self.block5(x4)
        p4 = self.up0(self.lat5(x5)) + self.lat4(x4)  # 1/8
        p3 = self.up1(p4) + self.lat3(x3)  # 1/4
        h = self.header(p3)
        return self.score(h), self.reg(h), self.logvar(h)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _pixor(in_channels: int, width: float, blocks: tuple[int, int, int, int]) -> nn.Module:
    return PIXOR(ModelConfig(in_channels=in_channels, width=width, blocks=blocks))


# config ``arch`` -> builder(in_channels, width, blocks); a new network is one class plus one line here
ARCHITECTURES = {"pixor": _pixor}


def build_network(arch: str, in_channels: int, width: float, blocks: tuple[int, int, int, int]) -> nn.Module:
    try:
        make = ARCHITECTURES[arch]
    except KeyError:
        raise ValueError(f"unknown architecture {arch!r} (known: {', '.join(ARCHITECTURES)})") from None
    return make(in_channels, width, blocks)
