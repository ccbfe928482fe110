"""Process-wide runtime set-up shared by every command that touches torch."""

from __future__ import annotations

import os
import subprocess
from functools import cache
from pathlib import Path


def tune_malloc() -> None:
    """Keep glibc from returning large freed blocks to the OS after every op.

    By default each tensor above the (dynamic) mmap threshold is a fresh mmap, so every op pays page
    faults; these thresholds (as MALLOC_MMAP_THRESHOLD_/MALLOC_TRIM_THRESHOLD_ would set them) make a
    DST-FNO training step about 9x faster (docs/decisions.md: malloc-thresholds).
    """
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        libc.mallopt(m_mmap_threshold, 32 * 1024 * 1024)  # glibc caps it at 32 MiB
        libc.mallopt(m_trim_threshold, 1024 * 1024 * 1024)
    except OSError:
        pass


@cache
def torch_setup():
    """Import torch once with the settings this project relies on, and return the module."""
    tune_malloc()
    import torch

    # Denormals slow CPU training by 2-10x on this platform (dependencies.md §7.1).
    torch.set_flush_denormal(True)
    threads = int(os.environ.get("FSDBENCH_THREADS", "0") or 0)
    if threads > 0:
        torch.set_num_threads(threads)
    return torch


def workdir() -> Path:
    """The artifacts home: $FSDBENCH_HOME, else ./runs. Created on demand."""
    root = Path(os.environ.get("FSDBENCH_HOME", "runs"))
    return root


@cache
def git_commit() -> str:
    """The fsdbench commit (with '+dirty' when the tree has uncommitted changes), or 'unknown'."""
    here = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5,
        ).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except Exception:
        return "unknown"


def package_versions() -> dict[str, str]:
    """Versions of the packages whose behaviour results depend on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("fsdbench", "torch", "numpy", "ompl", "gtsam", "pytorch-kinematics", "python-fcl"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def progress_bar(console, enabled: bool, *fields: str, every_unit: bool = False):
    """A rich Progress in the layout of every long stage: description, bar, done/total, the text
    columns `fields` (rich templates such as "loss {task.fields[loss]}"), elapsed time and ETA.
    Where the console is not a terminal (a pipe, a log file), plain lines instead (`PlainProgress`):
    one per finished unit with `every_unit` (a context, a query), else one per 10 s."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    if enabled and console is not None and not console.is_terminal:
        return PlainProgress(console, fields, interval=0.0 if every_unit else 10.0)
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    *(TextColumn(f) for f in fields), TimeElapsedColumn(), TimeRemainingColumn(),
                    console=console, disable=not enabled)


class PlainProgress:
    """The `Progress` calls the stages make (add_task, update), printed as one plain line per
    finished task and at most one line per `interval` seconds while it runs: done/total, the
    fields, the rate since the task started and the ETA."""

    def __init__(self, console, fields: tuple[str, ...], interval: float = 10.0):
        self.console, self.fields, self.interval = console, fields, interval
        self.tasks: list[dict] = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, description: str, total: float, completed: float = 0, **fields) -> int:
        import time

        now = time.perf_counter()
        self.tasks.append({"description": description, "total": total, "completed": completed, "start": completed,
                           "t0": now, "printed": now, "fields": fields})
        return len(self.tasks) - 1

    def update(self, task_id: int, advance: float = 0, completed: float | None = None, **fields) -> None:
        import time
        from types import SimpleNamespace

        task = self.tasks[task_id]
        task["completed"] = task["completed"] + advance if completed is None else completed
        task["fields"].update(fields)
        now = time.perf_counter()
        done = task["completed"] >= task["total"]
        if not done and now - task["printed"] < self.interval:
            return
        task["printed"] = now
        elapsed = now - task["t0"]
        rate = (task["completed"] - task["start"]) / elapsed if elapsed > 0 else 0.0
        eta = (task["total"] - task["completed"]) / rate if rate > 0 else float("nan")
        shown = SimpleNamespace(fields=task["fields"])
        extra = " ".join(f.format(task=shown) for f in self.fields)
        self.console.print(f"{task['description']}: {task['completed']:g}/{task['total']:g} {extra} | "
                           f"{rate:.3g}/s, {elapsed:.0f} s elapsed, ETA {eta:.0f} s", markup=False, highlight=False,
                           soft_wrap=True)
