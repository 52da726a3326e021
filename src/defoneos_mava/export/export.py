"""Export one stage's actor to ONNX, behind the council gate.

``export_policy`` reads top to bottom: read the checkpoint (bytes once), decide whether its
stage needs the council, check the approval (or the ``not-for-deployment`` stamp), build the
graph, check it against JAX, and only then write the file (temporary file, then rename). Every
refusal happens before anything is written.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

from ..council import load_bundle, load_roster, verify_approval
from ..council.files import read_bytes
from ..council.tally import BUNDLE_FIX
from ..errors import UserError
from ..learn.checkpoint import atomic_write_bytes
from .actor import ACTION_BOUNDS, ACTION_LAYOUT, actor_weights, observation_schema
from .graph import build_actor_model
from .parity import max_abs_error
from .source import CouncilRule, StageCheckpoint, council_rule, read_stage_checkpoint

POLICY_FORMAT = "defoneos-mava-policy/1"
NOT_FOR_DEPLOYMENT = "not-for-deployment"
PARITY_TOLERANCE = 1e-5  # max abs error of the normalised action against the JAX actor (parity.py says why not m/s)
PARITY_SAMPLES = 2048  # at every export; tests/test_export.py checks 10,000


@dataclasses.dataclass(frozen=True)
class ExportRequest:
    checkpoint: Path
    output: Path
    approval: Path | None = None
    roster: Path | None = None
    not_for_deployment: bool = False
    now: int | None = None  # unix seconds; None: the clock


@dataclasses.dataclass(frozen=True)
class ExportResult:
    output: Path
    checkpoint: Path
    stage: str
    observation_schema: str
    approval: str  # the bundle's sha256, "not-for-deployment" or "not-required"
    council: str  # the rule and where it came from
    tally: str | None
    parity_error: float


def _needs_approval(checkpoint: StageCheckpoint, rule: CouncilRule) -> str:
    if rule.level == "unknown":
        return f"whether stage {checkpoint.stage} needs the council cannot be read ({rule.source}), so an approval is required"
    return f"stage {checkpoint.stage} is marked bft_council: required (in {rule.source})"


def approval_stamp(request: ExportRequest, checkpoint: StageCheckpoint, rule: CouncilRule) -> tuple[str, str | None]:
    """(the metadata's approval value, the tally line). Refuses unless the release is approved
    or explicitly stamped not for deployment."""
    if request.not_for_deployment:
        if request.approval is not None:
            raise UserError("--approval and --not-for-deployment exclude each other", field="--not-for-deployment", fix="drop one: an approved file is for deployment")
        return NOT_FOR_DEPLOYMENT, None
    if request.approval is None:
        if rule.required:
            raise UserError(
                f"{_needs_approval(checkpoint, rule)} and no --approval was given; nothing was written",
                file=checkpoint.path,
                fix="pass --approval BUNDLE --roster ROSTER (docs/council.md), or --not-for-deployment for a file that must never fly",
            )
        return "not-required", None
    if request.roster is None:
        raise UserError("an approval is checked against a roster you trust, and none was given", field="--roster", fix="pass --roster FILE (the council's roster; the bundle's own copy cannot vouch for itself)")
    roster = load_roster(request.roster)
    bundle_bytes = read_bytes(request.approval, "approval bundle", BUNDLE_FIX)
    bundle = load_bundle(request.approval, bundle_bytes)  # the digest stamped below is of what was checked
    now = int(time.time()) if request.now is None else request.now
    result = verify_approval(bundle, roster, checkpoint.sha256, now, stage=checkpoint.stage)
    if not result.approved:
        raise UserError(
            f"the approval does not release this checkpoint: {result.summary()}; nothing was written",
            file=request.approval,
            fix=f"bring an approval of {checkpoint.path.name} (sha256 {checkpoint.sha256[:12]}…); check it with python -m defoneos_mava.council verify",
        )
    return hashlib.sha256(bundle_bytes).hexdigest(), result.summary()


def metadata(checkpoint: StageCheckpoint, schema: str, approval: str, tally: str | None, rule: str, parity: float) -> dict[str, str]:
    props = {
        "defoneos.format": POLICY_FORMAT,
        "defoneos.checkpoint_sha256": checkpoint.sha256,
        "defoneos.checkpoint_file": checkpoint.path.name,
        "defoneos.stage": checkpoint.stage,
        "defoneos.observation_schema": schema,
        "defoneos.action_bounds": json.dumps(list(ACTION_BOUNDS)),
        "defoneos.action_layout": ACTION_LAYOUT,
        "defoneos.inputs": "obs [batch, obs_dim] float32; agent_index [batch] int64, the agent slot 0..15 (blue team)",
        "defoneos.approval": approval,
        "defoneos.council": rule,
        "defoneos.parity_max_abs_error": f"{parity:.3e}",
    }
    if tally is not None:
        props["defoneos.approval_tally"] = tally
    return props


def export_policy(request: ExportRequest) -> ExportResult:
    if request.output.is_dir():
        raise UserError("is a folder", file=request.output, field="--output", fix="name the .onnx file to write")
    checkpoint = read_stage_checkpoint(request.checkpoint)
    rule = council_rule(checkpoint)
    approval, tally = approval_stamp(request, checkpoint, rule)
    weights = actor_weights(checkpoint.networks["actor"], str(checkpoint.path))
    schema = observation_schema(weights.obs_dim, str(checkpoint.path))
    bare = build_actor_model(weights, ACTION_BOUNDS, {}).SerializeToString()
    parity = max_abs_error(bare, weights, ACTION_BOUNDS, PARITY_SAMPLES)
    if not parity <= PARITY_TOLERANCE:
        raise RuntimeError(f"the ONNX graph differs from the JAX actor by {parity:.3g} (tolerance {PARITY_TOLERANCE}); this is a bug in export/, not in your files")
    model = build_actor_model(weights, ACTION_BOUNDS, metadata(checkpoint, schema, approval, tally, f"{rule.level} ({rule.source})", parity))
    atomic_write_bytes(request.output, model.SerializeToString())
    return ExportResult(request.output, checkpoint.path, checkpoint.stage, schema, approval, f"{rule.level} ({rule.source})", tally, parity)
