"""Count the operations of the fused physics kernel's Triton IR, on a machine without a GPU.

    .venv/bin/python scripts/fused_ir_ops.py [block]

Lowers one tick of the fused backend for an abstract H100 (Pallas' Triton lowering runs in
Python; only compiling the IR needs the GPU) and prints the operations inside the substep loop
by kind: how many divides, square roots (``tt.extern_elementwise``), selects and so on each
substep costs. It reaches into JAX internals (``jax._src.pallas.triton``) to name the device
and to catch the module, so it is tied to the pinned jax 0.11.2; benchmarks/README.md quotes
its divide counts.
"""

from __future__ import annotations

import collections
import re
import sys

import jax
from jax._src.pallas.triton import gpu_info, lowering
from jax._src.pallas.triton import pallas_call_registration as registration


def loop_ops(asm: str) -> collections.Counter:
    """Operations by name inside the first ``scf.for`` (the substeps) of a Triton module."""
    ops: collections.Counter = collections.Counter()
    depth, loop_depth = 0, None
    for line in asm.splitlines():
        if "scf.for" in line and loop_depth is None:
            loop_depth = depth
        m = re.search(r'=\s*"?([a-z_]+\.[a-z_.]+)', line) or re.search(r'^\s*"?([a-z_]+\.[a-z_.]+)', line)
        if m and loop_depth is not None:
            ops[m.group(1)] += 1
        depth += line.count("{") - line.count("}")
        if loop_depth is not None and depth <= loop_depth:
            loop_depth = None
    return ops


def main(block: int) -> None:
    registration.gpu_info_lib.get_gpu_info = lambda: gpu_info.get_gpu_info_from_version(gpu_info.GpuVersion.H100)
    modules = []
    lower = lowering.lower_jaxpr_to_triton_module

    def keep(*args, **kwargs):
        result = lower(*args, **kwargs)
        modules.append(result.module.operation.get_asm())
        return result

    registration.lowering.lower_jaxpr_to_triton_module = keep
    backend = jax.default_backend
    jax.default_backend = lambda: "gpu"  # build the kernel as a GPU run would, not the interpreter
    try:
        from defoneos_mava.bench.physics import Row, build_run

        run, state0 = build_run(Row("fused", "strix", drones=32, worlds=64, ticks=2, block=block))
    finally:
        jax.default_backend = backend
    run.trace(state0, jax.random.PRNGKey(1)).lower(lowering_platforms=("cuda",))
    ops = loop_ops(modules[0])
    print(f"substep loop: {sum(ops.values())} operations")
    for name, count in ops.most_common():
        print(f"  {name:28s} {count}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 128)
