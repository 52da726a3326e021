"""Which checkpoint file is exported, its bytes (read once), and whether its stage needs the
council.

``--checkpoint`` is a stage file (``RUN/stages/<id>.npz``) or a run folder; for a folder it is
the final stage's file, the last of the stages ``run.json`` lists, and an error if that stage
has not finished (an earlier stage is never exported silently). ``checkpoints/latest.npz`` is
training state, not a policy, and is refused with a pointer to the stage files.

The bytes are read once: their SHA-256 is the digest a council statement names, and the
networks are parsed from the same bytes, so the file cannot change between the check and the
export.

Whether a stage needs the council: the checkpoint's own document if it says (``bft_council``),
else the curriculum named in the run's ``run.json``, provided it is unchanged since the run
(its SHA-256 matches). When neither answers, approval is required: a release gate that cannot
read its rule stays shut.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tempfile
from pathlib import Path

from ..curriculum.runner import stage_file_template
from ..curriculum.schema import load_curriculum
from ..errors import UserError
from ..learn import checkpoint as ckpt

COUNCIL_LEVELS = ("required", "optional", "none")
CHECKPOINT_FIX = "pass a stage file (RUN/stages/<stage>.npz) or a run folder"


@dataclasses.dataclass(frozen=True)
class StageCheckpoint:
    path: Path
    sha256: str  # of the file's bytes: what a council statement names
    stage: str
    document: dict
    networks: dict  # {"actor", "critic", "value_norm"} as numpy arrays


@dataclasses.dataclass(frozen=True)
class CouncilRule:
    required: bool
    level: str  # "required" / "optional" / "none" / "unknown"
    source: str  # where the answer came from, for messages and metadata


def resolve_checkpoint(path: Path) -> Path:
    if not path.is_dir():
        return path
    run_json = path / "run.json"
    if not run_json.exists():
        raise UserError("this folder is not a run folder (no run.json)", file=path, fix=CHECKPOINT_FIX)
    try:
        stages = json.loads(run_json.read_text())["stages"]
        final = stages[-1]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        raise UserError("run.json does not list the run's stages", file=run_json, fix="pass the stage file itself (RUN/stages/<stage>.npz)") from None
    stage_file = path / "stages" / f"{final}.npz"
    if not stage_file.exists():
        raise UserError(f"the run's final stage {final!r} has not finished (no {stage_file.name})", file=path, fix="finish the run, or pass an earlier stage's file explicitly (RUN/stages/<stage>.npz)")
    return stage_file


def read_stage_checkpoint(path: Path) -> StageCheckpoint:
    path = resolve_checkpoint(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise UserError("checkpoint not found", file=path, fix=CHECKPOINT_FIX) from None
    except OSError as err:
        raise UserError(f"checkpoint cannot be read ({err.strerror})", file=path, fix=CHECKPOINT_FIX) from None
    with tempfile.TemporaryDirectory(prefix="defoneos-export-") as tmp:
        copy = Path(tmp) / path.name
        copy.write_bytes(data)
        try:
            if not any(name.startswith("['actor']") for name in ckpt.leaf_shapes(copy)):
                raise UserError("this checkpoint holds no actor network (checkpoints/latest.npz is training state, not a policy)", file=path, fix="export the stage file RUN/stages/<stage>.npz, or pass the run folder")
            networks, document = ckpt.load(copy, stage_file_template(copy))
        except UserError as err:
            if err.file == str(path):
                raise
            raise UserError(err.message, file=path, field=err.field, fix=CHECKPOINT_FIX if "corrupt" not in err.message else "re-copy it from the run, or re-run the stage") from None
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as err:
            # A manifest that parses as JSON but not as a manifest: damaged or not ours.
            raise UserError(f"checkpoint manifest is damaged ({err.__class__.__name__})", file=path, fix="re-copy it from the run, or re-run the stage") from None
    stage = document.get("stage") if isinstance(document, dict) else None
    if not isinstance(stage, str):
        raise UserError("the checkpoint's document names no stage", file=path, fix="export a stage file written by the trainer")
    return StageCheckpoint(path=path, sha256=hashlib.sha256(data).hexdigest(), stage=stage, document=document, networks=networks)


def _curriculum_path(named: str, run_dir: Path) -> Path | None:
    candidates = [Path(named)] if Path(named).is_absolute() else [Path(named), run_dir / named, run_dir.parent / named]
    return next((p for p in candidates if p.is_file()), None)


def council_rule(checkpoint: StageCheckpoint) -> CouncilRule:
    level = checkpoint.document.get("bft_council")
    if level in COUNCIL_LEVELS:
        return CouncilRule(level == "required", level, "the checkpoint's document")
    run_dir = checkpoint.path.parent.parent
    run_json = run_dir / "run.json"
    if checkpoint.path.parent.name != "stages" or not run_json.exists():
        return CouncilRule(True, "unknown", "no run.json beside the checkpoint")
    try:
        run = json.loads(run_json.read_text())
        named, recorded = run["curriculum"], run["curriculum_sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return CouncilRule(True, "unknown", f"{run_json} does not name its curriculum")
    found = _curriculum_path(named, run_dir)
    if found is None:
        return CouncilRule(True, "unknown", f"the run's curriculum {named} was not found")
    if hashlib.sha256(found.read_bytes()).hexdigest() != recorded:
        return CouncilRule(True, "unknown", f"the curriculum {found} has changed since the run")
    curriculum = load_curriculum(found)
    try:
        level = curriculum.stage(checkpoint.stage).bft_council
    except KeyError:
        return CouncilRule(True, "unknown", f"the curriculum {found} has no stage {checkpoint.stage!r}")
    return CouncilRule(level == "required", level, f"{found}")
