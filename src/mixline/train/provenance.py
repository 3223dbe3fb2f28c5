"""What produced a run: code version, libraries and machine, one entry per start or resume (a
resumed run may continue on other code), kept in RUN_DIR/provenance.json."""
from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import mixline
from mixline.data.atomic import atomic_write_text

SOURCE_DIR = Path(mixline.__file__).resolve().parent


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=SOURCE_DIR, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _code_version() -> tuple[str | None, bool | None]:
    """(commit, uncommitted changes to tracked files) of the checkout this package runs from."""
    top = _git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() / "src" / "mixline" != SOURCE_DIR:  # not a repo around site-packages
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return _git("rev-parse", "HEAD"), None if status is None else bool(status)


# Read when the training code is imported, so a long process (a sweep) records the code it runs,
# not a checkout that moved on meanwhile.
CODE_VERSION = _code_version()


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux; `platform.processor()` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def current() -> dict:
    """This process's code, libraries and machine (git fields are None outside a checkout)."""
    import mujoco
    import torch
    return {
        "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "mixline": mixline.__version__,
        "git_commit": CODE_VERSION[0],
        "git_dirty": CODE_VERSION[1],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "host": platform.node(),
        "cpu_model": cpu_model(),  # shared VMs move between hosts; torch's kernels depend on the CPU
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "argv": sys.argv,
    }


def record(run_dir: Path) -> list[dict]:
    """Appends this process's entry to RUN_DIR/provenance.json (atomically); returns all entries."""
    path = Path(run_dir) / "provenance.json"
    entries = json.loads(path.read_text()) if path.exists() else []
    entries.append(current())
    atomic_write_text(path, json.dumps(entries, indent=1))
    return entries
