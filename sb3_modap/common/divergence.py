"""Divergence detection: non-finite losses and weights, noticed on the device and reported at the next check."""

from __future__ import annotations

from collections.abc import Iterable

import torch as th

__all__ = ["NonFiniteError", "NonFiniteMonitor", "non_finite_tensors"]


class NonFiniteError(RuntimeError):
    """Training diverged: a loss or a weight became NaN or infinite."""


def non_finite_tensors(named: Iterable[tuple[str, th.Tensor]]) -> list[str]:
    """
    The names of the tensors holding a NaN or an infinity, with one host synchronisation for all of them.

    :param named: ``(name, tensor)`` pairs (e.g. ``module.named_parameters()``)
    :return: the names of the non-finite ones
    """
    names, flags = [], []
    for name, tensor in named:
        names.append(name)
        flags.append(th.isfinite(tensor.detach()).all())
    if not flags:
        return []
    finite = th.stack([flag.to(flags[0].device) for flag in flags]).cpu()
    return [name for name, ok in zip(names, finite.tolist()) if not ok]


class NonFiniteMonitor:
    """
    Remembers, on the device, the first step at which each watched loss was not finite.

    :meth:`watch` only queues device operations (no host synchronisation, so it costs nothing on a GPU's critical
    path); :meth:`first_non_finite` reads the flags back, once, at the checks (log dumps, iteration ends, saves).
    """

    def __init__(self) -> None:
        self.names: list[str] = []
        self._first_step: th.Tensor | None = None  # (n_names,), -1 while finite

    def watch(self, step: int, **losses: th.Tensor) -> None:
        """
        Record which of ``losses`` are not finite at gradient step ``step``.

        :param step: the gradient step (the number of updates so far)
        :param losses: the losses by name (scalars or tensors)
        """
        names = list(losses)
        if names != self.names:  # the first call (a model watches the same losses at every step)
            self.names, self._first_step = names, None
        finite = th.stack([th.isfinite(value.detach()).all() for value in losses.values()])
        if self._first_step is None:
            self._first_step = th.full((len(names),), -1, dtype=th.long, device=finite.device)
        self._first_step = th.where(~finite & (self._first_step < 0), step, self._first_step)

    def first_non_finite(self) -> tuple[str, int] | None:
        """The first loss found non-finite and its step (``None`` when all were finite); one host synchronisation."""
        if self._first_step is None:
            return None
        steps = self._first_step.cpu().tolist()
        bad = [(step, name) for name, step in zip(self.names, steps) if step >= 0]
        if not bad:
            return None
        step, name = min(bad)
        return name, step

    def reset(self) -> None:
        """Forget the flags (when the weights are replaced, e.g. by ``set_parameters``)."""
        self._first_step = None
        self.names = []
