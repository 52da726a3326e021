"""report.html: a tiny real run's report page parses, embeds real PNGs, shows the audit log as
verified (and a tampered log as failed, without crashing), the council's verdict from the run
folder, and escapes text from files; the redraw command writes it too."""

from __future__ import annotations

import base64
import hashlib
import html.parser
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT
from PIL import Image

from defoneos_mava.audit import verify_log
from defoneos_mava.council import ApprovalBundle, AuditCheckpoint, Reviewer, Roster, Statement, sign_verdict
from defoneos_mava.council.files import write_json
from defoneos_mava.council.keys import new_private_key, public_bytes
from defoneos_mava.curriculum import report, report_html


class Page(html.parser.HTMLParser):
    """What the tests look at: the text, the image sources, and any reference out of the page."""

    def __init__(self) -> None:
        super().__init__()
        self.text: list[str] = []
        self.images: list[str] = []
        self.external: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs["src"])
        for name in ("src", "href"):
            if name in attrs and not attrs[name].startswith(("data:", "#")):
                self.external.append(attrs[name])

    def handle_data(self, data):
        self.text.append(data)


def parse(path: Path) -> tuple[Page, str]:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    return page, " ".join(" ".join(page.text).split())


@pytest.fixture(scope="module")
def run_dir(tiny_run) -> Path:
    return tiny_run


def test_the_page_has_the_table_the_plots_and_a_verified_audit_log(run_dir):
    page, text = parse(run_dir / "report.html")
    log = verify_log(run_dir)
    results = json.loads((run_dir / "results.json").read_text())["results"]
    assert "s1_hover" in text and "hover-v0" in text and "not passed" in text
    assert f"{results[0]['episodes']:,}" in text and str(results[0]["audit_records"]) in text
    assert "verified" in text and "verification failed" not in text
    assert log.closed and "still writing" not in text  # the runner closes the log before the report
    assert log.key_id in text and log.root.hex() in text and log.last_hash.hex() in text and f"{log.size:,} in" in text
    assert "no release review yet" in text
    assert page.external == [] and "script" not in page.tags
    assert len(page.images) == 2  # reward by stage, one learning curve
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        data = base64.b64decode(src.split(",", 1)[1], validate=True)
        with Image.open(io.BytesIO(data)) as im:
            assert im.format == "PNG" and im.size[0] > 100
            im.verify()


def test_a_tampered_audit_log_shows_the_failure(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    segment = copy / "audit" / "segment-0000.mcap"
    data = bytearray(segment.read_bytes())
    data[len(data) // 2] ^= 0xFF
    segment.write_bytes(bytes(data))
    with pytest.raises(Exception) as expected:
        verify_log(copy)
    report.main([str(copy)])
    _, text = parse(copy / "report.html")
    assert "verification failed" in text and "s1_hover" in text
    assert " ".join(str(expected.value).split()) in text


def test_the_redraw_command_writes_it_and_refuses_a_folder_without_results(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / "report.html").unlink()
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "defoneos_mava.curriculum.report"]
    out = subprocess.run([*cmd, str(copy)], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert str(copy / "report.html") in out.stdout and "verified" in parse(copy / "report.html")[1]
    bad = subprocess.run([*cmd, str(tmp_path)], capture_output=True, text=True, timeout=120, env=env)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and "results.json" in bad.stderr
    assert "Traceback" not in bad.stderr and not (tmp_path / "report.html").exists()


def test_peak_device_memory_is_reported_where_the_backend_keeps_it(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    document = json.loads((copy / "results.json").read_text())
    assert document["results"][0]["peak_device_memory_bytes"] is None  # the CPU keeps no allocator statistics
    assert "Peak device memory" not in (copy / "report.md").read_text()
    document["results"][0]["peak_device_memory_bytes"] = 3 * 2**30 + 2**29  # as an accelerator reports it
    (copy / "results.json").write_text(json.dumps(document))
    report.main([str(copy)])
    assert "Peak device memory by the end of this stage: 3.50 GiB" in (copy / "report.md").read_text()


def test_a_kickstarted_stage_says_so_in_both_reports(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    assert "Kickstarted" not in (copy / "report.md").read_text()
    document = json.loads((copy / "results.json").read_text())
    document["results"][0]["learner"].update(teacher_coef=1.0, teacher_updates=400)
    (copy / "results.json").write_text(json.dumps(document))
    report.main([str(copy)])
    for name in ("report.md", "report.html"):
        assert "Kickstarted" in (copy / name).read_text() and "over 400 updates" in (copy / name).read_text()


NOW = 1_800_000_000


def _council(folder: Path, kinds: list[str], *, bundle: bool) -> None:
    keys = [new_private_key() for _ in range(3)]
    roster = Roster(1, NOW + 10**7, 2, tuple(Reviewer(f"reviewer <{i}>", public_bytes(k)) for i, k in enumerate(keys)))
    statement = Statement(checkpoint_sha256=hashlib.sha256(b"ckpt").hexdigest(), report_sha256="cc" * 32,
                          audit=AuditCheckpoint(size=3, root="dd" * 32), stage="s1_hover", expires=NOW + 10**6, issued=NOW)
    verdicts = [sign_verdict(k, statement.digest, v) for k, v in zip(keys, kinds)]
    folder.mkdir(parents=True)
    write_json(folder / "roster.json", roster.to_json())
    if bundle:
        write_json(folder / "s1.approval.json", ApprovalBundle(statement, tuple(verdicts), roster.to_json()).to_json())
    else:
        write_json(folder / "s1.statement.json", statement.to_json())
        for i, v in enumerate(verdicts):
            write_json(folder / "verdicts" / f"{i}.json", v.to_json())


@pytest.mark.parametrize("kinds, bundle, state", [
    (["approve", "approve", "reject"], True, "approved"),
    (["approve", "reject", "reject"], True, "rejected"),
    (["approve"], False, "pending"),
])
def test_the_council_verdict_in_the_run_folder(tmp_path, kinds, bundle, state):
    _council(tmp_path / "council", kinds, bundle=bundle)
    status = report_html.council_status(tmp_path, now=NOW)
    assert status.state == state and status.stage == "s1_hover"
    assert sorted(status.signers) == sorted((f"reviewer <{i}>", k) for i, k in enumerate(kinds))
    page = report_html._council_section(status)
    assert "reviewer &lt;0&gt;" in "".join(page) and "<0>" not in "".join(page)


def test_unreadable_council_files_are_shown_not_raised(tmp_path):
    (tmp_path / "council").mkdir()
    (tmp_path / "council" / "s1.approval.json").write_text("{not json")
    status = report_html.council_status(tmp_path, now=NOW)
    assert status.state == "unreadable" and "s1.approval.json" in status.summary


def test_text_from_files_is_escaped(tmp_path):
    run = {"curriculum_name": "<script>alert(1)</script>", "curriculum": "c.yaml", "curriculum_sha256": "0" * 64,
           "preset": "p", "seed": 0, "device": "cpu", "jax": "x"}
    page = report_html.render_html(run, ["stage"], [["<b>s</b>"]], frozenset(), tmp_path, [{"id": "a&b", "note": "<i>"}],
                                   report_html.AuditStatus(verified=False, error="bad <seg>"),
                                   report_html.CouncilStatus("none", "no release review yet"))
    assert "<script>" not in page and "&lt;script&gt;" in page and "<b>s</b>" not in page and "bad &lt;seg&gt;" in page
    assert "a&amp;b" in page and "<i>" not in page
