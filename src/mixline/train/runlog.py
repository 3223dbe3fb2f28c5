"""What both runners (PPO and offline) share: history.jsonl + TensorBoard logging, and
SIGINT/SIGTERM handling that lets a run finish its step, save and stop."""
from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
from pathlib import Path

from mixline.data.atomic import atomic_write_text
from mixline.train import provenance


class RunLog:
    """history.jsonl (one JSON record per line) and TensorBoard scalars under `run_dir/tb`."""

    def __init__(self, run_dir, tensorboard: bool = True):
        self.run_dir, self.tensorboard, self.writer = Path(run_dir), tensorboard, None

    def start(self, config: dict, history: list[dict]) -> None:
        """config.json, provenance.json (one more entry per start or resume), and history.jsonl
        rewritten to mirror the checkpoint (a resumed run drops what came after it)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        provenance.record(self.run_dir)
        atomic_write_text(self.run_dir / "config.json", json.dumps(config, indent=1))
        atomic_write_text(self.run_dir / "history.jsonl", "".join(json.dumps(r) + "\n" for r in history))

    def append(self, record: dict, step: int, purge_step: int, skip: str = "") -> None:
        """One record: a history line, and its finite numbers (but `skip`) as scalars at `step`."""
        with open(self.run_dir / "history.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if not self.tensorboard:
            return
        if self.writer is None:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=purge_step)
        for k, v in record.items():
            if k != skip and isinstance(v, (int, float)) and math.isfinite(v):
                self.writer.add_scalar(k, v, step)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@contextlib.contextmanager
def stop_on_signals(on_first=None):
    """Yields {"signal": None}; SIGINT/SIGTERM set it (the loop finishes its step, saves, stops); a
    second SIGINT raises KeyboardInterrupt at once. Handlers are restored on exit (main thread only)."""
    stop = {"signal": None}

    def handler(signum, frame):
        if stop["signal"] is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop["signal"] = signum
        if on_first is not None:
            on_first(signum)

    old = {}
    if threading.current_thread() is threading.main_thread():
        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)
