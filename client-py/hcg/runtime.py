"""Torch's CPU threads and device, for every command and training or evaluation loop.

The server simulates and plans on the same cores as the learner beside it, and torch's
spinning OpenMP threads would starve it: the loops run inside ``torch_threads(n)`` with the
config's ``threads`` (1 in the presets), and ``set_threads`` sets a command's own count.
Both also keep freed memory in the process (``keep_freed_memory``).
Needs the train extra (torch)."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import random
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

# glibc's mallopt parameters and the largest mmap threshold it accepts on 64-bit hosts.
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024


@functools.cache
def keep_freed_memory() -> bool:
    """Has glibc keep freed memory for the next allocation instead of handing it back to the
    system? A CPU step of the small networks allocates and frees the same few-MB tensors many
    times; by default each comes back from the kernel as fresh pages, and the page faults cost
    more than the arithmetic on them (docs/reports/performance.md#the-torch-side). Up to 32 MB
    a block is reused; larger ones are still mapped per use. Returns False where the C library
    is not glibc (nothing changed). Done once per process."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(
        mallopt(M_TRIM_THRESHOLD, 4 * MMAP_THRESHOLD_MAX)
    )


def set_threads(n: int) -> None:
    """torch's CPU threads set to ``n`` for the rest of the process (0: unchanged)."""
    keep_freed_memory()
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


def rng_state() -> dict:
    """The process's global random states (torch's CPU and CUDA generators, numpy's and
    Python's), as tensors and plain values a checkpoint loads with ``weights_only=True``:
    what a resumed loop restores (``set_rng_state``) to draw what it would have drawn."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, python_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss],
        "python": [version, list(internal), python_gauss],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restores what ``rng_state`` captured."""
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    version, internal, python_gauss = state["python"]
    random.setstate((version, tuple(internal), python_gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
