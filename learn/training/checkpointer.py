"""A run's checkpoints: last.pt at every checkpoint, best.pt when the checkpoint scores best so far,
and the restore of a run from its last.pt (exact resume: the weights, the optimiser and the
schedule, the step, the best score)."""

from __future__ import annotations

import math
from pathlib import Path

from torch import nn

from geoservice.errors import DataError
from geoservice.fileio import atomic_link
from learn.checkpoint import Checkpoint, ModelSpec, TrainState, save_checkpoint
from learn.config import TrainConfig


class Checkpointer:
    """Checkpoints of ``model`` (and ``pose_net``) with the state of ``optimizer`` and ``scheduler``
    in ``out``/checkpoints; only the main process (``writes``) writes. ``best_by``: what the scores
    are ("val_abs_rel" or "train_loss"); lower is better."""

    def __init__(self, out: Path, cfg: TrainConfig, spec: ModelSpec, model: nn.Module, pose_net: nn.Module | None,
                 optimizer, scheduler, best_by: str, writes: bool) -> None:
        self.dir = Path(out) / "checkpoints"
        self.cfg, self.spec, self.model, self.pose_net = cfg, spec, model, pose_net
        self.optimizer, self.scheduler = optimizer, scheduler
        self.best_by, self.writes = best_by, writes
        self.best_score = math.inf

    @property
    def last(self) -> Path:
        return self.dir / "last.pt"

    @property
    def best(self) -> Path:
        return self.dir / "best.pt"

    def restore(self, ckpt: Checkpoint, path: Path) -> int:
        """Load ``ckpt`` (read from ``path``) into the networks, the optimiser and the schedule; its step.
        DataError naming ``path`` for a checkpoint of another run."""
        if ckpt.spec != self.spec:
            raise DataError(path, "was written for another network or resolution; use another --out")
        self.model.load_state_dict(ckpt.model)
        if self.pose_net is not None:
            if ckpt.pose_net is None:
                raise DataError(path, "has no pose network but the config trains one")
            self.pose_net.load_state_dict(ckpt.pose_net)
        if ckpt.state is None:
            raise DataError(path, "holds no training state to resume from")
        self.optimizer.load_state_dict(ckpt.state.optimizer)
        self.scheduler.load_state_dict(ckpt.state.scheduler)
        # A run resumed with (or without) validation scores its checkpoints anew.
        self.best_score = ckpt.state.best_loss if ckpt.state.best_by == self.best_by else math.inf
        return ckpt.state.step

    def commit(self, step: int, score: float, loss: float) -> None:
        """Write last.pt at ``step`` (``loss``: the last step's), and best.pt when ``score`` is the best so far.

        A best checkpoint is written once, as best.pt, and last.pt becomes a second name of that file
        (Monodepth2-L's checkpoint with its optimiser state is 330 MB). best.pt first: a run killed
        in between resumes from the previous last.pt and scores this checkpoint again."""
        if score < self.best_score:
            self.best_score = score
            self._save(self.best, step, loss)
            if self.writes:
                atomic_link(self.best, self.last)
        else:
            self._save(self.last, step, loss)

    def _save(self, path: Path, step: int, loss: float) -> None:
        if not self.writes:
            return
        state = TrainState(step=step, optimizer=self.optimizer.state_dict(), scheduler=self.scheduler.state_dict(),
                           best_loss=self.best_score, loss=loss, best_by=self.best_by)
        save_checkpoint(path, Checkpoint(
            spec=self.spec, config=self.cfg.model_dump(), model=self.model.state_dict(),
            pose_net=None if self.pose_net is None else self.pose_net.state_dict(), state=state))
