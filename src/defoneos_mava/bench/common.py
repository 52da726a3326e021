"""What every benchmark records beside its numbers: the machine, the library versions, the
commit; and a timing helper that warms up, blocks on the device and takes the median."""

from __future__ import annotations

import os
import platform
import re
import statistics
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from ..sim.native import cpu_flags, cpu_info


def git_commit(root: Path) -> str:
    """The commit measured; DEFONEOS_COMMIT names it where the tree has no .git (device runs)."""
    if os.environ.get("DEFONEOS_COMMIT"):
        return os.environ["DEFONEOS_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        # A benchmark rewrites its own JSON under benchmarks/ after every row: that is not a change to what it measures.
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)benchmarks"], cwd=root, capture_output=True, text=True
        ).stdout
        return out.stdout.strip() + ("-dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine_name() -> str:
    """A file-name-safe name for this accelerator (GPU model) or CPU (model and core count)."""
    dev = jax.devices()[0]
    if dev.platform == "gpu":
        kind = dev.device_kind
    else:
        kind = f"cpu-{os.cpu_count()}core-{platform.machine()}"
    return re.sub(r"[^a-z0-9]+", "-", kind.lower()).strip("-")


def environment_record() -> dict[str, Any]:
    dev = jax.devices()[0]
    cpu, flags = cpu_info(), cpu_flags().split()
    return {
        "device_kind": dev.device_kind,
        "platform": dev.platform,
        "device_count": jax.device_count(),
        "cpu_model": cpu.get("model name", ""),
        # A "model name" can hide the generation ("AMD EPYC"): family and model name it, and the
        # widest vector unit is what the CPU code can use.
        "cpu_family_model": f"{cpu.get('cpu family', '?')}/{cpu.get('model', '?')}",
        "cpu_vectors": next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "asimd") if f in flags), ""),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def time_call(fn: Callable[[], Any], repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` after one warm-up call, blocking until results are ready."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times
