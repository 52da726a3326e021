"""Re-weighting without a restart: between chunks the runner re-reads the reward registry when
the file changed (mtime or size), and new weights of an unchanged program become new data in the
learner's env state and the evaluator's parameters, so nothing recompiles.

A registry that no longer loads keeps the old weights (a warning, and a record saying why); one
whose terms or expressions changed (``RewardProgram.structure``) would need a recompile, so it
takes effect at the next stage, which builds its env from the file as it then is.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..envs import reward_binding
from ..errors import UserError
from ..rewards.registry import RewardProgram


MISSING = (-1, -1)  # the signature of a file that cannot be read


def file_signature(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_mtime_ns, st.st_size


@dataclasses.dataclass(frozen=True)
class Reweight:
    """What one poll found. ``kind``: ``"weights"`` (new weights, applied), ``"structure"`` (the
    program changed; next stage), or ``"invalid"`` (the file does not load; old weights kept)."""

    kind: str
    weights: np.ndarray | None = None
    changes: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    program: RewardProgram | None = None
    message: str = ""
    digest: str = ""  # the registry's digest where ``program`` is left off (broadcast to other processes)

    @property
    def registry_digest(self) -> str:
        return self.program.registry_digest if self.program is not None else self.digest


@dataclasses.dataclass
class RegistryWatcher:
    path: Path
    task: object  # the stage env's family (names its profile)
    program: RewardProgram  # the one the stage compiled
    overrides: dict  # the stage's rewards on top of the profile
    weights: np.ndarray  # as running now
    signature: tuple[int, int] = (0, 0)

    @classmethod
    def start(cls, path: Path, task: object, program: RewardProgram, overrides: dict, weights: np.ndarray) -> RegistryWatcher:
        return cls(Path(path), task, program, dict(overrides), np.asarray(weights, np.float32), file_signature(Path(path)))

    def poll(self) -> Reweight | None:
        try:
            signature = file_signature(self.path)
        except OSError as err:  # e.g. mid-way through an editor's save; reported once, not every chunk
            signature, problem = MISSING, Reweight("invalid", message=f"{self.path}: {err.strerror}")
        else:
            problem = None
        if signature == self.signature:
            return None
        self.signature = signature
        if problem is not None:
            return problem
        try:
            program = reward_binding.program_for(self.task, self.path)
            weights = program.weights(self.overrides, field="rewards")
        except UserError as err:
            return Reweight("invalid", message=str(err))
        if program.structure != self.program.structure:
            return Reweight("structure", program=program, message="the reward terms or expressions changed; the new registry takes effect at the next stage")
        changes = {n: [float(a), float(b)] for n, a, b in zip(program.names, self.weights, weights) if a != b}
        self.program, self.weights = program, weights
        return Reweight("weights", weights=weights, changes=changes, program=program)
