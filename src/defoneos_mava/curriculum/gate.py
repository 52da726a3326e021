"""The stage gate and its statistics.

A stage passes when, over its seeded evaluation episodes (keys disjoint from every training
episode's), the one-sided 95 % Wilson lower bound of the success rate is at least the stage's
threshold and no evaluation episode had a hard-stop event. Besides the bound the report carries
the brochure's figures (mean normalised episode reward and its variance) and the mean
normalised reward of the worst 10 % of episodes.

"Normalised episode reward" here is the episode return per active agent per second of flight,
so stages of different team sizes and lengths read on one scale.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

Z_ONE_SIDED_95 = 1.6448536269514722


def wilson_bounds(successes: int, n: int, z: float = Z_ONE_SIDED_95) -> tuple[float, float]:
    """Wilson score interval (lower, upper) for a binomial rate; with the default z each bound
    is a one-sided 95 % bound."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclasses.dataclass(frozen=True)
class GateResult:
    passed: bool
    episodes: int
    successes: int
    success_rate: float
    lower_bound: float
    upper_bound: float
    threshold: float
    hard_stop_episodes: int
    mean_reward: float  # normalised: return per agent per second
    reward_variance: float
    worst_decile_reward: float
    crashes: int

    def summary(self) -> str:
        verdict = "PASS" if self.passed else "FAIL"
        return (
            f"{verdict}: success {self.successes}/{self.episodes} = {self.success_rate:.3f}, "
            f"95% lower bound {self.lower_bound:.3f} vs threshold {self.threshold:.2f}, hard stops {self.hard_stop_episodes}"
        )


def judge(success: np.ndarray, returns: np.ndarray, seconds: np.ndarray, hard_stops: np.ndarray, crashes: np.ndarray, *, threshold: float, agents: int) -> GateResult:
    """The gate over one evaluation: per-episode success, return, length in seconds, hard-stop
    ticks and crashes."""
    success = np.asarray(success, bool)
    n = int(success.size)
    k = int(success.sum())
    lower, upper = wilson_bounds(k, n)
    reward = np.asarray(returns, np.float64) / (max(agents, 1) * np.maximum(np.asarray(seconds, np.float64), 1e-9))
    worst = np.sort(reward)[: max(1, n // 10)]
    stops = int(np.sum(np.asarray(hard_stops) > 0))
    return GateResult(
        passed=bool(lower >= threshold and stops == 0),
        episodes=n,
        successes=k,
        success_rate=k / max(n, 1),
        lower_bound=lower,
        upper_bound=upper,
        threshold=threshold,
        hard_stop_episodes=stops,
        mean_reward=float(reward.mean()) if n else 0.0,
        reward_variance=float(reward.var()) if n else 0.0,
        worst_decile_reward=float(worst.mean()) if n else 0.0,
        crashes=int(np.sum(crashes)),
    )
