"""The progress channel of the workflows: one-line messages on stderr unless quiet."""
from __future__ import annotations

import sys


def stderr_log(quiet: bool):
    def log(msg: str) -> None:
        if not quiet:
            print(msg, file=sys.stderr, flush=True)
    return log


def progress_bar(quiet: bool, total: int, initial: int = 0, unit: str = "it", desc: str | None = None):
    """A tqdm bar on stderr, or None when quiet."""
    if quiet:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit=unit, dynamic_ncols=True, file=sys.stderr, desc=desc)


def train_to_end(runner, bar, progress) -> tuple[str, bool]:
    """`runner.train(progress)` with the bar and the runner closed whatever happens: (why it
    stopped, whether the ranks ended in sync)."""
    try:
        reason = runner.train(progress)
        in_sync = runner.ranks_in_sync()
    finally:
        if bar is not None:
            bar.close()
        runner.close()
    return reason, in_sync
