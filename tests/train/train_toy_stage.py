"""A toy training stage for the trainer's tests: a small MLP regressing random tensors.

Deterministic per index (the dataset is generated from a seed once), so data order is the only
thing the sampler decides; optional dropout exercises the RNG state a resume must restore.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.data import Dataset

from occtens.train.logging import MetricWindow
from occtens.train.trainer import TrainStage


@dataclass
class ToyConfig:
    dim_in: int = 6
    hidden: int = 16
    dropout: float = 0.0

    def validate(self) -> None:
        if self.dim_in < 1 or self.hidden < 1:
            raise ValueError("dim_in and hidden must be >= 1")


class ToyData(Dataset):
    def __init__(self, n: int, dim_in: int, seed: int = 123) -> None:
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, dim_in, generator=g)
        w = torch.randn(dim_in, 1, generator=g)
        self.y = torch.tanh(self.x @ w) + 0.1 * torch.randn(n, 1, generator=g)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": self.x[i], "y": self.y[i]}


class ToyNet(nn.Module):
    def __init__(self, cfg: ToyConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(cfg.dim_in, cfg.hidden), nn.Tanh(), nn.Dropout(cfg.dropout), nn.Linear(cfg.hidden, 1)
        )

    def forward(self, x_BD: torch.Tensor) -> torch.Tensor:
        return self.net(x_BD)


class ToyStage(TrainStage):
    name = "toy"

    def __init__(self, n_train: int = 40, n_val: int = 10, cfg: ToyConfig | None = None,
                 nan_at_call: int | None = None, inf_grad_at_call: int | None = None,
                 crash_at_call: int | None = None) -> None:
        self.cfg = cfg or ToyConfig()
        self.n_train, self.n_val = n_train, n_val
        self.nan_at_call, self.inf_grad_at_call, self.crash_at_call = nan_at_call, inf_grad_at_call, crash_at_call
        self.calls = 0

    def build_model(self) -> nn.Module:
        return ToyNet(self.cfg)

    def model_config(self) -> ToyConfig:
        return self.cfg

    def train_dataset(self) -> Dataset:
        return ToyData(self.n_train, self.cfg.dim_in, seed=123)

    def val_dataset(self) -> Dataset | None:
        return ToyData(self.n_val, self.cfg.dim_in, seed=456) if self.n_val else None

    def data_description(self) -> str:
        return "the toy training set"

    def training_step(self, model, batch, step):
        self.calls += 1
        if self.crash_at_call is not None and self.calls == self.crash_at_call:
            raise RuntimeError("simulated crash")
        pred = model(batch["x"])
        err = (pred - batch["y"]) ** 2
        loss = err.mean()
        if self.nan_at_call is not None and self.calls == self.nan_at_call:
            loss = loss * float("nan")
        if self.inf_grad_at_call is not None and self.calls == self.inf_grad_at_call:
            # finite loss (0), non-finite gradient: d sqrt(u)/du at u = 0
            loss = loss + torch.sqrt((pred * 0.0).pow(2).sum())
        # a (sum, count) metric: count = elements, here equal to the batch
        return loss, {"mse_sum": (err.sum(), err.numel()), "abs_err": (pred - batch["y"]).abs().mean()}

    def validate(self, model, batches, env):
        window = MetricWindow()
        for batch in batches:
            err = (model(batch["x"]) - batch["y"]) ** 2
            window.add({"mse": (err.sum(), err.numel())}, default_count=len(err))
        return window.reduce(env.device)
