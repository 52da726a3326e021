"""``python -m defoneos_mava.views.viewer OUT_DIR --czml FILE``: a folder that plays a CZML
offline — the built page (``viewer/dist``, made by ``scripts/viewer``: our index.html and
CesiumJS's own build with its Natural Earth II imagery) and the CZML beside it.

Browsers refuse CesiumJS's web workers and ``fetch`` on pages opened from ``file://``, so the
folder is served, from this machine only: ``python -m http.server -b 127.0.0.1 -d OUT_DIR``,
then http://127.0.0.1:8000/index.html?czml=episode.czml.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from ..errors import UserError, exit_on_user_error
from ..fileio import fsync_dir

CZML_NAME = "episode.czml"
# viewer/dist of the checkout this module lives in (src/defoneos_mava/views/viewer.py).
REPO_DIST = Path(__file__).resolve().parents[3] / "viewer" / "dist"
DIST_ENV = "DEFONEOS_VIEWER_DIST"


def default_dist() -> Path:
    return Path(os.environ[DIST_ENV]) if os.environ.get(DIST_ENV) else REPO_DIST


def check_dist(dist: Path) -> Path:
    dist = Path(dist)
    missing = [name for name in ("index.html", "viewer.js", "Cesium/Cesium.js", "Cesium/Assets/Textures/NaturalEarthII/tilemapresource.xml") if not (dist / name).is_file()]
    if missing:
        raise UserError(f"the built viewer is missing {', '.join(missing)}", file=dist,
                        fix=f"run scripts/viewer (it runs npm ci in viewer/ and assembles viewer/dist), or set {DIST_ENV} to a built dist")
    return dist


def check_output_dir(out: Path) -> Path:
    """A viewer folder is made whole or not at all: refuse one that exists with files in it, or
    whose parent cannot take it."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError("the viewer folder exists and is not empty", file=out, fix="name a new folder or remove this one")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise UserError("the parent of the viewer folder does not exist", file=parent, fix="create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError("the parent of the viewer folder is not writable", file=parent, fix="choose a folder you can write to")
    return out


def write_viewer(out: Path, czml_text: str, *, dist: Path | None = None) -> Path:
    """Copy the built page and the CZML into ``out`` (made beside it, then renamed into place,
    so a failure leaves no half folder); return the page's relative URL to open."""
    out = check_output_dir(out)
    dist = check_dist(dist if dist is not None else default_dist())
    tmp = out.resolve().parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(dist, tmp)
        (tmp / CZML_NAME).write_text(czml_text, encoding="utf-8")
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
        fsync_dir(out.resolve().parent)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise UserError(f"could not write the viewer folder: {err.strerror or err}", file=out) from err
    return f"index.html?czml={CZML_NAME}"


def serve_hint(out: Path, url: str) -> str:
    return f"viewer: {out} (serve it: python -m http.server -b 127.0.0.1 -d {out} 8000, then open http://127.0.0.1:8000/{url})"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.views.viewer", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", type=Path, help="the folder to make (new, or empty)")
    p.add_argument("--czml", type=Path, required=True, help="the CZML document to play (from replay --czml)")
    p.add_argument("--dist", type=Path, default=None, help=f"the built page (default: ${DIST_ENV} or {REPO_DIST})")
    return p


def read_czml(path: Path) -> str:
    import json

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError("no such CZML file", file=path) from None
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"could not read the CZML: {err}", file=path) from err
    try:
        packets = json.loads(text)
    except json.JSONDecodeError as err:
        raise UserError(f"not JSON: {err.msg}", file=path, line=err.lineno) from None
    if not isinstance(packets, list) or not packets or not isinstance(packets[0], dict) or packets[0].get("id") != "document":
        raise UserError("not a CZML document (a JSON list whose first packet has id \"document\")", file=path)
    from czml3 import Document
    from pydantic import ValidationError

    try:  # czml3's models read it back: a document CesiumJS would choke on stops here
        Document.model_validate(packets)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(x) for x in first.get("loc", ()))
        raise UserError(f"not a valid CZML document: {where}: {first.get('msg')}", file=path) from None
    return text


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    text = read_czml(args.czml)
    url = write_viewer(args.out_dir, text, dist=args.dist)
    print(serve_hint(args.out_dir, url))


if __name__ == "__main__":
    main(sys.argv[1:])
