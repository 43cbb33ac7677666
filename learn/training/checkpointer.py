"""A run's checkpoints: last.pt at every checkpoint (what resuming needs: the weights, the optimiser and
the schedule, the step, the best score), best.pt when the checkpoint scores best so far (what
inference needs: the weights and the spec, a third of last.pt's size), and the restore of a run from
its last.pt (exact resume)."""

from __future__ import annotations

import math
from pathlib import Path

from torch import nn

from geoservice.errors import DataError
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
        if ckpt.state is None or not ckpt.state.resumable:
            raise DataError(path, "holds the weights only (as best.pt does, for inference), no training state: "
                                  f"resume from the run's last.pt ({self.last})")
        self.optimizer.load_state_dict(ckpt.state.optimizer)
        self.scheduler.load_state_dict(ckpt.state.scheduler)
        # A run resumed with (or without) validation scores its checkpoints anew.
        self.best_score = ckpt.state.best_loss if ckpt.state.best_by == self.best_by else math.inf
        return ckpt.state.step

    def commit(self, step: int, score: float, loss: float) -> None:
        """Write last.pt at ``step`` (``loss``: the last step's), and before it best.pt, without the
        training state, when ``score`` is the best so far. best.pt first: a run killed in between
        resumes from the previous last.pt and scores this checkpoint again."""
        if score < self.best_score:
            self.best_score = score
            self._save(self.best, step, loss, resumable=False)
        self._save(self.last, step, loss)

    def _save(self, path: Path, step: int, loss: float, resumable: bool = True) -> None:
        if not self.writes:
            return
        state = TrainState(step=step, optimizer=self.optimizer.state_dict() if resumable else None,
                           scheduler=self.scheduler.state_dict() if resumable else None,
                           best_loss=self.best_score, loss=loss, best_by=self.best_by)
        save_checkpoint(path, Checkpoint(
            spec=self.spec, config=self.cfg.model_dump(), model=self.model.state_dict(),
            pose_net=None if self.pose_net is None else self.pose_net.state_dict(), state=state))
