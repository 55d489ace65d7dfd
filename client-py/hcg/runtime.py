"""Torch's CPU threads and device, for every command and training or evaluation loop.

The server simulates and plans on the same cores as the learner beside it, and torch's
spinning OpenMP threads would starve it: the loops run inside ``torch_threads(n)`` with the
config's ``threads`` (1 in the presets), and ``set_threads`` sets a command's own count.
Needs the train extra (torch)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


def set_threads(n: int) -> None:
    """torch's CPU threads set to ``n`` for the rest of the process (0: unchanged)."""
    if n > 0:
        torch.set_num_threads(n)


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's CPU threads set to ``n`` inside (0: unchanged), restored after."""
    before = torch.get_num_threads()
    set_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pick_device(name: str) -> torch.device:
    """A torch device by name; ``auto`` is cuda when available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def local_device(name: str) -> torch.device:
    """The driver's device ``name`` where this process runs (a Ray actor): cpu when it names
    another and this node has no GPU."""
    return torch.device(name if name == "cpu" or torch.cuda.is_available() else "cpu")
