"""tqdm bars for long loops, off when a caller (a test, a log file) asks for quiet."""

from __future__ import annotations

from tqdm import tqdm


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(enabled: bool, **kwargs):
    return tqdm(dynamic_ncols=True, **kwargs) if enabled else _Silent()
