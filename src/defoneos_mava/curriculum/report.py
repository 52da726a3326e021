"""What a run leaves behind for people: the JSONL metrics log, TensorBoard event files, and at
the end a markdown run report with the per-stage table and PNG plots.

The JSONL log is the source of truth for curves (one line per chunk, one per gate attempt);
the report and the plots are rebuilt from it and the stage results, so
``python -m defoneos_mava.curriculum.report RUN_DIR`` can redraw them for any run.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never a window
import matplotlib.pyplot as plt  # noqa: E402
from tensorboardX import SummaryWriter  # noqa: E402

from ..errors import UserError, exit_on_user_error  # noqa: E402
from ..learn.checkpoint import atomic_write_bytes  # noqa: E402
from .report_html import kickstart_note, write_html_report  # noqa: E402


class MetricsLog:
    """Appends records to ``metrics.jsonl`` and scalars to TensorBoard. On resume the log is cut
    back to the checkpoint's offset and TensorBoard purges steps after the checkpoint, so a
    killed-and-resumed run logs every chunk exactly once."""

    def __init__(self, run_dir: Path, offset: int | None = None, purge_step: int | None = None) -> None:
        self.path = run_dir / "metrics.jsonl"
        run_dir.mkdir(parents=True, exist_ok=True)
        if offset is not None and self.path.exists():
            with open(self.path, "r+b") as f:
                f.truncate(offset)
        self._file = open(self.path, "ab")
        self._tb = SummaryWriter(logdir=str(run_dir / "tensorboard"), purge_step=purge_step, flush_secs=10)

    @property
    def offset(self) -> int:
        self._file.flush()
        return self._file.tell()

    def write(self, record: dict[str, Any], step: int, scalars: dict[str, float] | None = None) -> None:
        self._file.write((json.dumps(record, sort_keys=True) + "\n").encode())
        self._file.flush()
        os.fsync(self._file.fileno())
        for name, value in (scalars or {}).items():
            self._tb.add_scalar(name, value, step)

    def close(self) -> None:
        self._file.close()
        self._tb.close()


def read_metrics(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _fmt_time(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


STAGE_HEADER = ("stage", "env", "gate", "episodes", "env-steps", "wall time", "agent-steps/s", "success (95 % interval)",
                "threshold", "mean reward (var)", "worst 10 %", "audit records")
STAGE_NUMERIC = frozenset({3, 4, 5, 6, 8, 10, 11})  # right-aligned columns


def stage_cells(results: list[dict]) -> list[tuple[str, ...]]:
    """One row of plain-text cells per stage: the table both report.md and report.html show."""
    rows = []
    for r in results:
        g = r.get("gate") or {}
        verdict = {True: "pass", False: "not passed"}.get(r.get("passed"), "not run")
        success = f"{g['success_rate']:.3f} ({g['lower_bound']:.3f} to {g['upper_bound']:.3f})" if g else "-"
        reward = f"{g['mean_reward']:.3f} ({g['reward_variance']:.3f})" if g else "-"
        worst = f"{g['worst_decile_reward']:.3f}" if g else "-"
        audit = str(r["audit_records"]) if r.get("audit_records") is not None else "-"
        rows.append((r["id"], r["env"], verdict, f"{r['episodes']:,}", f"{r['world_steps']:,}", _fmt_time(r["wall_s"]),
                     f"{r['agent_steps_per_s']:.3g}", success, f"{r['threshold']:.2f}", reward, worst, audit))
    return rows


def _stage_rows(results: list[dict]) -> list[str]:
    align = "| " + " | ".join("---:" if i in STAGE_NUMERIC else "---" for i in range(len(STAGE_HEADER))) + " |"
    rows = ["| " + " | ".join(STAGE_HEADER) + " |", align]
    for cells in stage_cells(results):
        cells = tuple("**not passed**" if c == "not passed" and i == 2 else c for i, c in enumerate(cells))
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def plot_reward_by_stage(results: list[dict], path: Path) -> None:
    done = [r for r in results if r.get("gate")]
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(done) + 2), 3.2))
    names = [r["id"] for r in done]
    values = [r["gate"]["mean_reward"] for r in done]
    colours = ["tab:green" if r.get("passed") else "tab:red" for r in done]
    ax.bar(names, values, color=colours)
    ax.set_ylabel("mean reward per agent-second")
    ax.set_title("Evaluation reward by stage (green: gate passed)")
    ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_learning_curve(records: list[dict], stage: str, path: Path) -> None:
    chunks = [r for r in records if r.get("kind") == "chunk" and r["stage"] == stage and r["episodes"] > 0]
    gates = [r for r in records if r.get("kind") == "gate" and r["stage"] == stage]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    x = [r["stage_episodes"] for r in chunks]
    ax.plot(x, [r["success_rate"] for r in chunks], label="training success (stochastic policy)", color="tab:blue")
    if gates:
        ax.plot([g["stage_episodes"] for g in gates], [g["lower_bound"] for g in gates], "o", color="tab:orange", label="gate: 95 % lower bound")
        ax.axhline(gates[-1]["threshold"], color="grey", lw=0.8, ls="--", label="threshold")
    ax.set_xlabel("training episodes")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax2 = ax.twinx()
    ax2.plot(x, [r["mean_reward"] for r in chunks], color="tab:green", alpha=0.6, label="mean reward per agent-second")
    ax2.set_ylabel("mean reward per agent-second", color="tab:green")
    ax.set_title(f"{stage}: learning curve")
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(run_dir: Path, run: dict, results: list[dict]) -> Path:
    """Write ``report.md``, ``report.html`` (self-contained, with the audit status and the
    council verdict: see report_html) and ``plots/*.png`` for the stages in ``results``."""
    records = read_metrics(run_dir)
    plots = run_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    plot_reward_by_stage(results, plots / "reward_by_stage.png")
    for r in results:
        plot_learning_curve(records, r["id"], plots / f"curve_{r['id']}.png")
    lines = [
        f"# Run report: {run['curriculum_name']}",
        "",
        f"- curriculum: `{run['curriculum']}` (sha256 `{run['curriculum_sha256'][:16]}`), preset `{run['preset']}`, seed {run['seed']}",
        f"- device: {run['device']}; jax {run['jax']}",
        f"- stages run: {', '.join(r['id'] for r in results)}",
        "",
        "Gate: one-sided 95 % Wilson lower bound of the evaluation success rate >= the threshold, and no hard-stop event, "
        "over seeded evaluation episodes disjoint from the training ones. Rewards are per active agent per second of flight. "
        "Wall time includes compilation and evaluation. Audit records: the entries the stage wrote to the signed, hash-chained audit log.",
        "",
        *_stage_rows(results),
        "",
        "![mean reward by stage](plots/reward_by_stage.png)",
        "",
    ]
    for r in results:
        lines += [f"## {r['id']}", "", r.get("note", ""), ""]
        if kick := kickstart_note(r.get("learner") or {}):
            lines += [kick, ""]
        if r.get("peak_device_memory_bytes"):
            lines += [f"Peak device memory by the end of this stage: {r['peak_device_memory_bytes'] / 2**30:.2f} GiB (the process's peak over its devices).", ""]
        lines += [f"![{r['id']} learning curve](plots/curve_{r['id']}.png)", ""]
    path = run_dir / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    write_html_report(run_dir, run, STAGE_HEADER, stage_cells(results), STAGE_NUMERIC, results)
    return path


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        raise UserError("expected one argument, the run folder", fix="python -m defoneos_mava.curriculum.report RUN_DIR")
    run_dir = Path(args[0])
    results_file = run_dir / "results.json"
    if not results_file.is_file():
        raise UserError("not found: is this a run folder?", file=results_file, fix="pass the folder the trainer wrote (it holds results.json)")
    try:
        state = json.loads(results_file.read_text())
        run, results = state["run"], state["results"]
    except (ValueError, KeyError, TypeError) as err:
        raise UserError(f"is not a results file the trainer wrote ({err})", file=results_file) from None
    path = write_report(run_dir, run, results)
    print(path)
    print(run_dir / "report.html")


if __name__ == "__main__":
    main()
