"""The training loop shared by DecNet and Deep MANC: Adam, learning rate halved on a
validation plateau, early stop, best weights kept, a progress bar with the losses in dB."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def fit(model, step_loss: Callable, val_loss: Callable, *, lr: float, epochs: int,
        steps_per_epoch: int, patience: int, desc: str, progress: bool = True,
        clip: float | None = None, min_gain_db: float = 0.05) -> dict:
    """Train ``model`` in place. ``step_loss()`` draws one training batch and returns its
    loss tensor; ``val_loss()`` returns the validation loss (called without gradients).
    Stops when the validation loss has not improved by ``min_gain_db`` for ``patience``
    epochs and restores the best weights. Returns the loss curve and its summary."""
    import torch

    from .progress import progress_bar

    if epochs > 0:  # (torch.optim's first use imports torch._dynamo: seconds)
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=2)
    with torch.no_grad():
        v0 = 10 * np.log10(float(val_loss()))
    best, stale = v0, 0
    best_state = {k: t.detach().clone() for k, t in model.state_dict().items()}
    curve = [{'epoch': 0, 'train_db': None, 'val_db': round(float(v0), 3), 'lr': lr}]
    t0 = time.perf_counter()
    bar = progress_bar(range(epochs), desc=desc, disable=not progress, unit='epoch')
    for epoch in bar:
        model.train()
        losses = []
        for _ in range(steps_per_epoch):
            loss = step_loss()
            opt.zero_grad()
            loss.backward()
            if clip is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
            opt.step()
            losses.append(float(loss.detach()))
        model.eval()
        with torch.no_grad():
            v = float(val_loss())
        sched.step(v)
        train_db, val_db = 10 * np.log10(np.mean(losses)), 10 * np.log10(v)
        curve.append({'epoch': epoch + 1, 'train_db': round(float(train_db), 3),
                      'val_db': round(float(val_db), 3), 'lr': opt.param_groups[0]['lr']})
        bar.set_postfix(train=f'{train_db:.1f} dB', val=f'{val_db:.1f} dB')
        if val_db < best - min_gain_db:
            best, stale = val_db, 0
            best_state = {k: t.detach().clone() for k, t in model.state_dict().items()}
        else:
            stale += 1
            if stale >= patience:
                break
    bar.close()
    model.load_state_dict(best_state)
    return {'curve': curve, 'best_val_db': float(best), 'init_val_db': round(float(v0), 3),
            'epochs_run': len(curve) - 1, 'stopped_early': len(curve) - 1 < epochs,
            'train_seconds': round(time.perf_counter() - t0, 1)}


def tensors_of(model) -> dict[str, np.ndarray]:
    """A torch model's parameters as numpy arrays (what a checkpoint stores)."""
    return {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
