"""Which kernels a compiled call spends its time in, and which part of the env step each belongs to.

``trace_call`` runs a compiled call under JAX's profiler (``jax.profiler.trace`` with a
Perfetto trace, part of jaxlib: no other tool), reads back the kernels the device ran (on a GPU
the CUDA kernels CUPTI saw, on the CPU the XLA thunks), and names each kernel's part of the step
from the optimised HLO: every operation the env emits carries an ``env.<part>`` label in its op
name (``envs.core.stage``), and a fusion is put in the part most of its operations come from.
Kernels XLA did not emit from this module's instructions (library GEMMs, for instance) are
listed under their own names as ``unmatched``."""

from __future__ import annotations

import collections
import gzip
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import jax

_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_CALLS = re.compile(r"calls=%?([\w.\-]+)")
_STAGE = re.compile(r"(?:^|[/(])(?:env|sim)\.(\w+)")  # under vmap a label reads vmap(env.<part>); the physics tick alone carries sim.<part>
UNLABELLED = "unlabelled"


def _normal(name: str) -> str:
    """Kernel names replace the dots and dashes of HLO instruction names with underscores."""
    return re.sub(r"[.\-]", "_", name)


def _stage_of(line: str) -> str | None:
    """The outermost ``env.<part>`` label of an instruction's op name, if it has one."""
    m = _OP_NAME.search(line)
    if not m:
        return None
    labels = _STAGE.findall(m.group(1))
    return labels[0] if labels else None


def hlo_stages(hlo_text: str) -> dict[str, str]:
    """Instruction name (as kernels are named) -> the part of the step it belongs to, for every
    instruction of an optimised HLO module; a fusion takes the part most of its operations
    carry."""
    per_computation: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    lines_of: dict[str, list[str]] = collections.defaultdict(list)
    current = None
    for line in hlo_text.splitlines():
        if current is None:
            m = _COMPUTATION.match(line)
            if m:
                current = m.group(1)
            continue
        if line.startswith("}"):
            current = None
            continue
        lines_of[current].append(line)
        stage = _stage_of(line)
        if stage:
            per_computation[current][stage] += 1
    stages = {}
    for lines in lines_of.values():
        for line in lines:
            m = _INSTRUCTION.match(line)
            if not m:
                continue
            called = _CALLS.search(line)
            votes = per_computation.get(called.group(1)) if called else None
            stage = votes.most_common(1)[0][0] if votes else _stage_of(line)
            stages[_normal(m.group(1))] = stage or UNLABELLED
    return stages


def _kernel_events(trace: dict) -> tuple[list[dict], bool]:
    """The trace's kernel events and whether they came from a device: those on a device's
    tracks if there is one (GPU), else the spans on the host's XLA threads (thunks, and the
    executor's own spans, which ``summarise`` drops for not naming an instruction)."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    process = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    thread = {(e["pid"], e.get("tid")): e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "thread_name"}
    devices = {pid for pid, name in process.items() if name.startswith("/device:") and "CPU" not in name}
    spans = [e for e in events if e.get("ph") == "X" and "dur" in e]
    if devices:
        return [e for e in spans if e["pid"] in devices], True
    return [e for e in spans if thread.get((e["pid"], e.get("tid")), "").startswith("tf_XLA")], False


def summarise(trace: dict, stages: dict[str, str], calls: int) -> dict[str, Any]:
    """Per part of the step and per kernel: microseconds and launches per call."""
    events, on_device = _kernel_events(trace)
    by_kernel: dict[str, list[float]] = collections.defaultdict(list)
    for e in events:
        name = (e.get("args") or {}).get("hlo_op") or e["name"]
        by_kernel[name].append(float(e["dur"]))
    kernels = []
    for name, durations in by_kernel.items():
        key = _normal(name)
        if key not in stages and not on_device:
            continue  # a host span of the executor, not a thunk
        if name.startswith("while") and not on_device:
            continue  # a CPU while loop's span contains its body's thunks: counted there
        kernels.append(
            {
                "kernel": name,
                "stage": stages.get(key, "unmatched"),
                "us_per_call": sum(durations) / calls,
                "launches_per_call": len(durations) / calls,
            }
        )
    kernels.sort(key=lambda k: -k["us_per_call"])
    per_stage: dict[str, dict[str, float]] = collections.defaultdict(lambda: {"us_per_call": 0.0, "launches_per_call": 0.0})
    for k in kernels:
        per_stage[k["stage"]]["us_per_call"] += k["us_per_call"]
        per_stage[k["stage"]]["launches_per_call"] += k["launches_per_call"]
    ordered = dict(sorted(per_stage.items(), key=lambda kv: -kv[1]["us_per_call"]))
    return {
        "calls": calls,
        "kernel_us_per_call": sum(k["us_per_call"] for k in kernels),
        "stages": ordered,
        "kernels": kernels,
        # XLA's GPU command buffers (CUDA graphs) show in a trace as one name for all their
        # kernels; run with XLA_FLAGS=--xla_gpu_enable_command_buffer= to see each kernel.
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "event_args_sample": [e.get("args") for e in events[:3]],
    }


def trace_call(compiled, args: tuple, calls: int = 5) -> dict[str, Any]:
    """Run ``compiled(*args)`` ``calls`` times under the profiler and summarise its kernels."""
    jax.block_until_ready(compiled(*args))  # warm, outside the trace
    stages = hlo_stages(compiled.as_text())
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            out = None
            for _ in range(calls):
                out = compiled(*args)
            jax.block_until_ready(out)
        found = sorted(Path(tmp).rglob("perfetto_trace.json.gz"))
        if not found:
            raise RuntimeError(f"the profiler wrote no perfetto_trace.json.gz under {tmp}")
        with gzip.open(found[-1], "rt") as f:
            trace = json.load(f)
    return summarise(trace, stages, calls)
