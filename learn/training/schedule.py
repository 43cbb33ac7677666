"""What each step of a run sees, drawn from the seed alone so that a resumed run takes the same steps:
the samples of every batch (an epoch's permutation from (seed, epoch), cut into the processes'
shares), the optimiser and the learning rate."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch.utils.data import DataLoader, Dataset

from learn.config import TrainConfig
from learn.data.batch import collate
from learn.data.dataset import DepthDataset
from learn.training.distributed import DistEnv


def lr_factor(cfg: TrainConfig, step: int, total_steps: int, steps_per_epoch: int,
              time_fraction: float = 0.0) -> float:
    """Learning-rate multiplier at ``step``: paper = halved halfway; official = x0.1 every 15 epochs.

    ``time_fraction``: the part of ``run.time_budget_s`` already spent (0 without a budget). A run with
    a time budget ends when either its steps or its time run out, so "halfway" (and the official epoch
    15 of 30) is whichever of the two comes first.
    """
    if cfg.optim.schedule == "paper":
        return 0.5 if step >= total_steps // 2 or time_fraction >= 0.5 else 1.0
    epoch_steps = 15 * steps_per_epoch
    stages = max(step // epoch_steps, int(time_fraction * cfg.optim.epochs // 15))
    return 0.1 ** stages


def optimiser_and_schedule(cfg: TrainConfig, params: list[torch.nn.Parameter], total_steps: int, steps_per_epoch: int,
                           time_fraction: Callable[[], float]):
    """Adam over ``params`` and its learning-rate schedule (:func:`lr_factor`); ``time_fraction``: the
    part of the run's time budget spent, read at every step."""
    # The fused kernel: one pass over the parameters instead of a dozen ops per tensor (Monodepth2-L's
    # 27.5 M parameters on 2 AVX2 cores: 19 against 85 ms a step).
    optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, betas=(0.9, 0.999), weight_decay=cfg.optim.weight_decay,
                                 fused=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(cfg, s, total_steps, steps_per_epoch, time_fraction()))
    return optimizer, scheduler


class Batches(torch.utils.data.Sampler):
    """Index lists of this process for steps ``start``..``stop``: step k is batch k % n of the epoch
    k // n permutation (drawn from seed and epoch), cut into ``world`` shares."""

    def __init__(self, n: int, batch: int, seed: int, start: int, stop: int, rank: int, world: int) -> None:
        self.n, self.batch, self.seed, self.start, self.stop = n, batch, seed, start, stop
        self.rank, self.world = rank, world
        self.per_epoch = n // batch

    def __len__(self) -> int:
        return self.stop - self.start

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        epoch, perm = -1, None
        for step in range(self.start, self.stop):
            e, k = divmod(step, self.per_epoch)
            if e != epoch:
                g = torch.Generator().manual_seed(self.seed * 1_000_003 + e)
                perm, epoch = torch.randperm(self.n, generator=g).tolist(), e
            idx = perm[k * self.batch:(k + 1) * self.batch]
            yield [(e, i) for i in idx[self.rank::self.world]]


class EpochIndexed(Dataset):
    """The dataset addressed by (epoch, index), so DataLoader workers see the epoch of every sample."""

    def __init__(self, ds: DepthDataset) -> None:
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        epoch, index = key
        if self.ds.epoch != epoch:
            self.ds.set_epoch(epoch)
        return self.ds[index]


def batch_loader(dataset: DepthDataset, cfg: TrainConfig, start: int, stop: int, env: DistEnv) -> DataLoader:
    """The batches of this process for steps ``start``..``stop`` (:class:`Batches`), collated."""
    sampler = Batches(len(dataset), cfg.data.batch_size, cfg.run.seed, start, stop, env.rank, env.world)
    return DataLoader(EpochIndexed(dataset), batch_sampler=sampler, collate_fn=collate,
                      num_workers=cfg.data.num_workers, persistent_workers=False, pin_memory=env.device.type == "cuda")
