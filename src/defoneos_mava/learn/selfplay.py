"""The self-play opponent pool and Elo-style ratings.

The learner plays frozen snapshots of itself. Every ``snapshot_every`` chunks the current actor
is frozen into the history (bounded; the oldest beyond the bound drop out, except the first).
Each chunk the pool's P slots are filled with the latest snapshot and P - 1 drawn uniformly from
the history by a generator seeded from (run seed, stage, chunk), so the draw is the same after a
resume. The last ``scripted`` slots are the family's scripted red team instead (``SCRIPTED``): a
fixed opponent, the one the stage's gate flies against, so the learner cannot drift into beating
only its own past selves, and its record against that team forecasts the gate. Ratings use the
logistic Elo expectation; a chunk's games against one opponent count as one match scored by the
learner's points fraction (wins + draws / 2 over games), so the step size does not grow with the
number of worlds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

ELO_START = 1000.0
ELO_K = 16.0
SCRIPTED = -1  # a slot index: the scripted red team flies this world group
SCRIPTED_NAME = "scripted"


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

    def draw(self, slots: int, seed: tuple[int, ...], scripted: int = 0) -> list[int]:
        """Indices into ``snapshots`` for the P slots: the latest, then uniform draws, then
        ``scripted`` slots of ``SCRIPTED``."""
        rng = np.random.default_rng(list(seed))
        latest = len(self.snapshots) - 1
        flown = slots - scripted
        drawn = [latest] + [int(i) for i in rng.integers(0, len(self.snapshots), size=flown - 1)] if flown else []
        return drawn + [SCRIPTED] * scripted

    def stacked(self, indices: list[int]) -> dict:
        """The slots' actors stacked (P, ...); a scripted slot holds the latest snapshot's, unused."""
        latest = len(self.snapshots) - 1
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[self.snapshots[latest if i == SCRIPTED else i] for i in indices])

    def name_of(self, index: int) -> str:
        return SCRIPTED_NAME if index == SCRIPTED else self.names[index]

    def score(self, indices: list[int], outcomes: np.ndarray) -> None:
        """``outcomes`` (P, 3): the learner's wins, draws, losses against each slot's opponent."""
        for slot, idx in enumerate(indices):
            wins, draws, losses = (int(x) for x in outcomes[slot])
            games = wins + draws + losses
            if games == 0:
                continue
            name = self.name_of(idx)
            self.ratings.setdefault(name, ELO_START)
            rec = self.record.setdefault(name, [0, 0, 0])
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
