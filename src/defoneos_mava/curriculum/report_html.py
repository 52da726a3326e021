"""The run report as one self-contained HTML page: ``RUN/report.html`` beside ``report.md``.

Everything the page shows is inside the file (plots as base64 PNG data URIs, inline CSS, no
script, no network), so it can be mailed or archived as it is. Besides the per-stage table and the
plots of ``report.md`` it shows two things a reader should not take on trust:

- the audit status: the log verified now, by ``audit.verify_log`` (record count, chain head,
  Merkle root, signing key id), or the verifier's error message when it fails;
- the council verdict on the release, read from ``RUN/council/`` (docs/council.md): an approval
  bundle is tallied again here; a statement with verdicts but no bundle is pending; nothing
  there is "no release review yet".

Every piece of text from a file goes through ``html.escape``.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import time
from collections.abc import Sequence
from pathlib import Path

from ..errors import UserError
from ..fileio import atomic_write

COUNCIL_DIR = "council"

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 76em; color: #222; line-height: 1.4; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
th { background: #f3f3f3; }
code { font-size: 0.9em; word-break: break-all; }
.status { display: inline-block; padding: 0.2em 0.7em; border-radius: 0.3em; font-weight: bold; color: #fff; }
.ok { background: #2e7d32; } .bad { background: #c62828; } .wait { background: #8d6e00; } .none { background: #616161; }
img { max-width: 100%; border: 1px solid #eee; }
"""


@dataclasses.dataclass(frozen=True)
class AuditStatus:
    verified: bool
    records: int | None = None
    segments: int | None = None
    chain_head: str | None = None  # hash of the last record (hex)
    root: str | None = None  # RFC 9162 Merkle root over all records (hex)
    key_id: str | None = None
    closed: bool | None = None
    notes: tuple[str, ...] = ()
    error: str | None = None  # the verifier's message when it fails


@dataclasses.dataclass(frozen=True)
class CouncilStatus:
    state: str  # "approved", "rejected" (a tally short of approval), "pending", "unreadable" or "none"
    summary: str
    stage: str | None = None
    signers: tuple[tuple[str, str], ...] = ()  # (reviewer, verdict) for each counted or found verdict
    notes: tuple[str, ...] = ()


def kickstart_note(learner: dict) -> str:
    """What a reader of the report must know when the stage's loss was also pulled towards the
    family's scripted pilot (``PPOConfig.teacher_coef``), else ''."""
    coef = float(learner.get("teacher_coef", 0.0))
    if coef <= 0:
        return ""
    return (
        f"Kickstarted: the actor's loss also pulled the policy towards the family's scripted pilot's actions "
        f"with a weight of {coef:g} falling linearly to 0 over {int(learner['teacher_updates'])} updates. "
        "The gate flew the learned actor alone."
    )


def audit_status(run_dir: Path) -> AuditStatus:
    """Verify the run's audit log now; a failure is a status to show, not an exception."""
    from ..audit import verify_log

    try:
        log = verify_log(run_dir)
    except UserError as err:  # VerificationError included
        return AuditStatus(verified=False, error=str(err))
    except Exception as err:  # noqa: BLE001 - the end of a finished run must not die writing its report
        return AuditStatus(verified=False, error=f"the verifier stopped with {type(err).__name__}: {err}")
    return AuditStatus(
        verified=True, records=log.size, segments=len(log.segments), chain_head=log.last_hash.hex(),
        root=log.root.hex(), key_id=log.key_id, closed=log.closed, notes=log.notes,
    )


def _reviewer_names(roster) -> dict[str, str]:
    return {kid: r.name for kid, r in roster.by_key_id().items()} if roster is not None else {}


def council_status(run_dir: Path, now: int | None = None) -> CouncilStatus:
    """The release review found in ``RUN/council/``: ``*approval.json`` (a tally bundle),
    ``roster.json`` (the roster to count against; else the bundle's own copy, a record only),
    ``*statement.json`` and ``verdicts/*.json`` (a review still collecting verdicts)."""
    from ..council import load_bundle, load_roster, load_statement, parse_roster, parse_signed_verdict, tally
    from ..council.files import read_json
    from ..council.roster import key_id

    folder = run_dir / COUNCIL_DIR
    if not folder.is_dir():
        return CouncilStatus("none", "no release review yet")
    now = int(time.time()) if now is None else now
    roster_path = folder / "roster.json"
    try:
        roster = load_roster(roster_path) if roster_path.exists() else None
        bundles = sorted(folder.glob("*approval.json"))
        if bundles:
            bundle = load_bundle(bundles[-1])
            notes = []
            if roster is None:
                if bundle.roster is None:
                    raise UserError("holds no roster copy and the folder has no roster.json", file=bundles[-1],
                                    fix="put the council's roster.json beside it")
                roster = parse_roster(bundle.roster)
                notes.append("counted against the roster copy inside the bundle (no council/roster.json here to trust)")
            result = tally(bundle.statement, roster, bundle.verdicts, now)
            names = _reviewer_names(roster)
            signers = tuple(sorted(
                (names.get(key_id(v.public_key), v.reviewer or key_id(v.public_key)[:12]), v.verdict)
                for v in bundle.verdicts if key_id(v.public_key) in result.counted
            ))
            state = "approved" if result.approved else "rejected"
            return CouncilStatus(state, result.summary(), bundle.statement.stage, signers,
                                 tuple(notes) + result.ignored + result.refusals)
        statements = sorted(folder.glob("*statement.json"))
        if statements:
            statement = load_statement(statements[-1])
            found = []
            for path in sorted((folder / "verdicts").glob("*.json")):
                found.append(parse_signed_verdict(read_json(path, "verdict", "sign it with python -m defoneos_mava.council sign"), path.name))
            names = _reviewer_names(roster)
            signers = tuple(sorted((names.get(key_id(v.public_key), v.reviewer or key_id(v.public_key)[:12]), v.verdict) for v in found))
            if roster is not None:
                counted = tally(statement, roster, found, now)
                summary = f"pending: {counted.counts} so far (approve-reject-abstain), quorum {counted.threshold}, not yet tallied"
            else:
                summary = f"pending: {len(found)} verdict(s) collected, not yet tallied"
            return CouncilStatus("pending", summary, statement.stage, signers)
    except UserError as err:
        return CouncilStatus("unreadable", f"the release review files cannot be read: {err}")
    return CouncilStatus("none", "no release review yet")


def _cell(value: object, numeric: bool = False) -> str:
    return f'<td class="num">{html.escape(str(value))}</td>' if numeric else f"<td>{html.escape(str(value))}</td>"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], numeric: frozenset[int]) -> list[str]:
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    out += ["<tr>" + "".join(_cell(v, i in numeric) for i, v in enumerate(row)) + "</tr>" for row in rows]
    return out + ["</table>"]


def _png(path: Path, alt: str) -> str:
    """An <img> with the PNG inside it; a plot that is missing or not a PNG says so instead."""
    data = path.read_bytes() if path.exists() else b""
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return f"<p>(plot {html.escape(path.name)} is missing)</p>"
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode("ascii")}">'


def _audit_section(a: AuditStatus) -> list[str]:
    if not a.verified:
        return ['<p><span class="status bad">verification failed</span></p>', f"<p>{html.escape(a.error or '')}</p>"]
    rows = [
        ("records", f"{a.records:,} in {a.segments} segment(s)"),
        ("chain head (last record hash)", a.chain_head),
        ("Merkle root", a.root),
        ("signing key id", f"{a.key_id} (the key the log declares: proves self-consistency; pin it with "
                           "python -m defoneos_mava.audit verify --key)"),
        ("closed", "yes" if a.closed else "no (the run was still writing when this was checked)"),
    ]
    out = ['<p><span class="status ok">verified</span></p>', "<table>"]
    out += [f"<tr><th>{html.escape(k)}</th><td><code>{html.escape(str(v))}</code></td></tr>" for k, v in rows]
    out.append("</table>")
    if a.notes:
        out += ["<ul>", *(f"<li>{html.escape(n)}</li>" for n in a.notes), "</ul>"]
    return out


def _council_section(c: CouncilStatus) -> list[str]:
    css = {"approved": "ok", "rejected": "bad", "unreadable": "bad", "pending": "wait"}.get(c.state, "none")
    label = c.state if c.state != "none" else "no release review yet"
    out = [f'<p><span class="status {css}">{html.escape(label)}</span> {html.escape(c.summary if c.state != "none" else "")}</p>']
    if c.stage:
        out.append(f"<p>stage under review: {html.escape(c.stage)}</p>")
    if c.signers:
        out += _table(["reviewer", "verdict"], c.signers, frozenset())
    if c.notes:
        out += ["<ul>", *(f"<li>{html.escape(n)}</li>" for n in c.notes), "</ul>"]
    return out


def render_html(run: dict, header: Sequence[str], rows: Sequence[Sequence[str]], numeric: frozenset[int],
                plots: Path, stages: Sequence[dict], audit: AuditStatus, council: CouncilStatus) -> str:
    title = f"Run report: {run['curriculum_name']}"
    meta = [
        f"curriculum: {run['curriculum']} (sha256 {run['curriculum_sha256'][:16]}), preset {run['preset']}, seed {run['seed']}",
        f"device: {run['device']}; jax {run['jax']}",
        f"stages run: {', '.join(r['id'] for r in stages)}",
    ]
    body = [
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        # No network: nothing may load from anywhere but this file.
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; style-src 'unsafe-inline'\">",
        f"<title>{html.escape(title)}</title>", f"<style>{CSS}</style>", "</head>", "<body>",
        f"<h1>{html.escape(title)}</h1>", "<ul>", *(f"<li>{html.escape(m)}</li>" for m in meta), "</ul>",
        "<p>Gate: one-sided 95 % Wilson lower bound of the evaluation success rate &gt;= the threshold, and no hard-stop "
        "event, over seeded evaluation episodes disjoint from the training ones. Rewards are per active agent per second "
        "of flight. Wall time includes compilation and evaluation.</p>",
        "<h2>Stages</h2>", *_table(header, rows, numeric),
        "<h2>Audit log</h2>", *_audit_section(audit),
        "<h2>Release review (council)</h2>", *_council_section(council),
        "<h2>Plots</h2>", _png(plots / "reward_by_stage.png", "mean reward by stage"),
    ]
    for r in stages:
        body += [f'<h3 id="stage-{html.escape(r["id"])}">{html.escape(r["id"])}</h3>']
        for text in (r.get("note"), kickstart_note(r.get("learner") or {})):
            if text:
                body.append(f"<p>{html.escape(text)}</p>")
        body.append(_png(plots / f"curve_{r['id']}.png", f"{r['id']} learning curve"))
    body += ["</body>", "</html>", ""]
    return "\n".join(body)


def write_html_report(run_dir: Path, run: dict, header: Sequence[str], rows: Sequence[Sequence[str]],
                      numeric: frozenset[int], stages: Sequence[dict]) -> Path:
    page = render_html(run, header, rows, numeric, run_dir / "plots", stages, audit_status(run_dir), council_status(run_dir))
    path = run_dir / "report.html"
    atomic_write(path, page.encode("utf-8"))
    return path
