"""The self-play opponent pool and Elo-style ratings.

The learner plays frozen snapshots of itself. Every ``snapshot_every`` chunks the current actor
is frozen into the history (bounded; the oldest beyond the bound drop out, except the first).
Each chunk the pool's P slots are filled with the latest snapshot and P - 1 drawn uniformly from
the history by a generator seeded from (run seed, stage, chunk), so the draw is the same after a
resume. Ratings use the logistic Elo expectation; a chunk's games against one snapshot count as
one match scored by the learner's points fraction (wins + draws / 2 over games), so the step
size does not grow with the number of worlds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

ELO_START = 1000.0
ELO_K = 16.0


@dataclasses.dataclass
class SnapshotPool:
    snapshots: list[dict]  # actor parameters (host arrays)
    names: list[str]
    ratings: dict[str, float]  # name -> Elo; "learner" is the live policy
    record: dict[str, list[int]]  # name -> [wins, draws, losses] of the learner against it
    capacity: int = 16

    @classmethod
    def empty(cls, capacity: int = 16) -> "SnapshotPool":
        return cls(snapshots=[], names=[], ratings={"learner": ELO_START}, record={}, capacity=capacity)

    def add(self, actor: dict, name: str) -> None:
        self.snapshots.append(jax.device_get(actor))
        self.names.append(name)
        self.ratings.setdefault(name, self.ratings["learner"])
        self.record.setdefault(name, [0, 0, 0])
        if len(self.snapshots) > self.capacity:  # keep the first (the stage's starting policy)
            del self.snapshots[1], self.names[1]

    def draw(self, slots: int, seed: tuple[int, ...]) -> list[int]:
        """Indices into ``snapshots`` for the P slots: the latest, then uniform draws."""
        rng = np.random.default_rng(list(seed))
        latest = len(self.snapshots) - 1
        return [latest] + [int(i) for i in rng.integers(0, len(self.snapshots), size=slots - 1)]

    def stacked(self, indices: list[int]) -> dict:
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[self.snapshots[i] for i in indices])

    def score(self, indices: list[int], outcomes: np.ndarray) -> None:
        """``outcomes`` (P, 3): the learner's wins, draws, losses against each slot's snapshot."""
        for slot, idx in enumerate(indices):
            wins, draws, losses = (int(x) for x in outcomes[slot])
            games = wins + draws + losses
            if games == 0:
                continue
            name = self.names[idx]
            rec = self.record[name]
            rec[0] += wins
            rec[1] += draws
            rec[2] += losses
            mine, theirs = self.ratings["learner"], self.ratings[name]
            expected = 1.0 / (1.0 + 10.0 ** ((theirs - mine) / 400.0))
            delta = ELO_K * ((wins + 0.5 * draws) / games - expected)
            self.ratings["learner"] = mine + delta
            self.ratings[name] = theirs - delta

    def document(self) -> dict:
        return {"names": list(self.names), "ratings": dict(self.ratings), "record": {k: list(v) for k, v in self.record.items()}, "capacity": self.capacity}
