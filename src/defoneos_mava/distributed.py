"""Several processes, one training run: ``jax.distributed.initialize`` from environment variables,
and the few rules that keep the processes in step.

One process per host, every process runs the same program (JAX's multi-controller model). The
learner's mesh spans every process's devices, so each array of the learner state is one global
array whose worlds are split over all hosts; XLA all-reduces the gradients across them.

Who does what:

- every process builds the same envs and learners and calls every jitted function in the same
  order (a process that skips one leaves the others waiting in a collective);
- only process 0 (the *writer*) touches the run folder: run.json, checkpoints, stage files,
  metrics, TensorBoard, the report and the audit log. Other processes need no disk; what they
  must read from the run folder (a checkpoint to resume, an earlier stage's networks, the reward
  registry's latest weights) process 0 reads and broadcasts (``from_writer``).

Environment (read by ``group_from_env``; JAX's own ``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` are accepted as fallbacks):

``DEFONEOS_COORDINATOR``    host:port of process 0 (it listens there; the others connect)
``DEFONEOS_NUM_PROCESSES``  how many processes (hosts) take part
``DEFONEOS_PROCESS_ID``     this process's index, 0 .. NUM_PROCESSES-1 (an indexed Job's
                            ``JOB_COMPLETION_INDEX``)
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import pickle
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import numpy as np

from .errors import UserError

ENV_COORDINATOR = "DEFONEOS_COORDINATOR"
ENV_NUM_PROCESSES = "DEFONEOS_NUM_PROCESSES"
ENV_PROCESS_ID = "DEFONEOS_PROCESS_ID"
# JAX reads these itself in jax.distributed.initialize; we accept them so a launcher that sets
# only JAX's names works too.
JAX_FALLBACKS = {ENV_COORDINATOR: "JAX_COORDINATOR_ADDRESS", ENV_NUM_PROCESSES: "JAX_NUM_PROCESSES", ENV_PROCESS_ID: "JAX_PROCESS_ID"}
DOCS = "docs/training.md, 'Several GPUs and several hosts'"

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class ProcessGroup:
    """Where this process stands in a multi-process run."""

    coordinator: str  # host:port of process 0
    num_processes: int
    process_id: int

    @property
    def is_writer(self) -> bool:
        return self.process_id == 0


def _read(environ: Mapping[str, str], name: str) -> str | None:
    value = environ.get(name) or environ.get(JAX_FALLBACKS[name])
    return value.strip() if value else None


def _integer(environ: Mapping[str, str], name: str) -> int:
    raw = _read(environ, name)
    if raw is None:
        raise UserError("--distributed needs this environment variable", field=name, fix=f"set {name} (or {JAX_FALLBACKS[name]}); see {DOCS}")
    try:
        return int(raw)
    except ValueError:
        raise UserError(f"{raw!r} is not an integer", field=name, fix=f"set {name} to a whole number; see {DOCS}") from None


def group_from_env(environ: Mapping[str, str] | None = None) -> ProcessGroup:
    """The process group the environment describes; a ``UserError`` naming the variable for
    anything missing or out of range."""
    environ = os.environ if environ is None else environ
    coordinator = _read(environ, ENV_COORDINATOR)
    if coordinator is None:
        raise UserError("--distributed needs the coordinator's address", field=ENV_COORDINATOR, fix=f"set {ENV_COORDINATOR}=HOST:PORT of process 0 (e.g. trainer-0.trainer:1234); see {DOCS}")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"{coordinator!r} is not HOST:PORT", field=ENV_COORDINATOR, fix="give the host name or address of process 0 and a port, e.g. trainer-0.trainer:1234")
    num = _integer(environ, ENV_NUM_PROCESSES)
    if num < 1:
        raise UserError(f"{num} processes", field=ENV_NUM_PROCESSES, fix="set it to the number of hosts (1 or more)")
    pid = _integer(environ, ENV_PROCESS_ID)
    if not 0 <= pid < num:
        raise UserError(f"process id {pid} is out of range for {num} processes", field=ENV_PROCESS_ID, fix=f"set it to 0 .. {num - 1} (an indexed Job's JOB_COMPLETION_INDEX)")
    return ProcessGroup(coordinator=coordinator, num_processes=num, process_id=pid)


def initialize(group: ProcessGroup) -> None:
    """Join the run. Must come before anything creates a JAX array or asks for devices: JAX
    fixes its backends (and so the device list) the first time they are used."""
    import jax

    # On CPU hosts (tests, a laptop pair) cross-process collectives go through gloo; GPUs use NCCL.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=group.coordinator, num_processes=group.num_processes, process_id=group.process_id)


def process_count() -> int:
    import jax

    return jax.process_count()


def is_writer() -> bool:
    """Whether this process owns the run folder (process 0; the only one in a plain run)."""
    import jax

    return jax.process_index() == 0


def to_host(tree: T) -> T:
    """``tree`` as numpy arrays on every process. Arrays split over other hosts' devices are
    gathered first, so every process must call this at the same point (it is a collective in a
    multi-process run; a plain ``device_get`` otherwise)."""
    import jax
    from jax.experimental import multihost_utils

    def one(x: Any) -> Any:
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True)) if not x.is_fully_replicated else np.asarray(x.addressable_data(0))
        return np.asarray(x) if isinstance(x, jax.Array) else x

    return jax.tree_util.tree_map(one, tree)


_BARRIER_NUMBERS = itertools.count()
BARRIER_TIMEOUT_S = 3600  # the slowest host's compile of a full-preset chunk, with room to spare


def barrier(name: str) -> None:
    """Wait until every process is here. Through the coordination service, not a device
    collective: a collective's first run must find its peers within a fixed rendezvous time
    (gloo on CPUs: 30 s), which a host that compiles slower, or misses the compilation cache,
    can exceed. One process: nothing to wait for."""
    if process_count() == 1:
        return
    from jax._src import distributed as jax_distributed

    jax_distributed.global_state.client.wait_at_barrier(f"defoneos/{name}/{next(_BARRIER_NUMBERS)}", BARRIER_TIMEOUT_S * 1000)


def compiled_in_step(fn: Callable[..., Any], name: str) -> Callable[..., Any]:
    """``fn`` (a jitted function) compiled on its first call, then a ``barrier``, then run: so
    the first run's collectives start on every process at about the same time. Later calls run
    the same executable (their arguments must keep the first call's shapes and shardings, as
    the learner's state does)."""
    executable: list[Any] = []

    def call(*args: Any) -> Any:
        if not executable:
            executable.append(fn.lower(*args).compile())
            barrier(f"{name}-compiled")
        return executable[0](*args)

    return call


@dataclasses.dataclass(frozen=True)
class _Failed:
    error: BaseException


def from_writer(read: Callable[[], T]) -> T:
    """``read()`` on process 0, its result (any picklable value) on every process. An exception
    raised there is raised on every process, so a bad file stops the whole run with the same
    message instead of leaving the others waiting. Every process must call it at the same point."""
    if process_count() == 1:
        return read()
    from jax.experimental import multihost_utils

    if is_writer():
        try:
            value: Any = read()
        except Exception as err:  # noqa: BLE001 - re-raised below, on every process
            value = _Failed(err)
        payload = np.frombuffer(pickle.dumps(value), np.uint8)
    else:
        payload = np.zeros((0,), np.uint8)
    # Two broadcasts: the length first, since every process must pass arrays of the same shape.
    size = int(multihost_utils.broadcast_one_to_all(np.int64(payload.size)))
    buffer = payload if is_writer() else np.zeros((size,), np.uint8)
    received = pickle.loads(np.asarray(multihost_utils.broadcast_one_to_all(buffer)).tobytes())
    if isinstance(received, _Failed):
        raise received.error
    return received


def peak_device_memory_bytes() -> int | None:
    """The most memory any local accelerator has held since the process started (XLA's
    allocator statistics); None where the backend keeps none (the CPU)."""
    import jax

    peaks = [int(stats.get("peak_bytes_in_use", 0)) for device in jax.local_devices() if (stats := device.memory_stats())]
    return max(peaks) if peaks else None
