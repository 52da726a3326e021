"""Write k8s/schema/kinds.json: JSON Schemas of the Kubernetes kinds under k8s/, exported from
the official Python client's models (``kubernetes``, generated from the Kubernetes OpenAPI
document; its models forbid unknown fields and check types strictly).

The project does not depend on ``kubernetes``; run this with it on the path, e.g.

    pip install --target /tmp/k8s-env kubernetes==37.0.3
    PYTHONPATH=/tmp/k8s-env python scripts/k8s_schema.py

tests/test_k8s.py validates the manifests against the file this writes, and against the models
themselves where ``kubernetes`` is importable.
"""

from __future__ import annotations

import json
from importlib import metadata
from pathlib import Path

from kubernetes.client import models

# (apiVersion, kind) -> the client's model.
KINDS = {
    ("batch/v1", "Job"): models.V1Job,
    ("v1", "Service"): models.V1Service,
    ("v1", "ConfigMap"): models.V1ConfigMap,
    ("v1", "PersistentVolumeClaim"): models.V1PersistentVolumeClaim,
}
OUT = Path(__file__).resolve().parents[1] / "k8s" / "schema" / "kinds.json"


def _strip_descriptions(node, *, names: bool = False):
    """Descriptions and titles are most of the bytes and none of the checks (``names``: the keys
    are field names, e.g. under ``properties``, and are all kept)."""
    if isinstance(node, dict):
        return {k: _strip_descriptions(v, names=k in ("properties", "$defs") and not names) for k, v in node.items() if names or k not in ("description", "title")}
    if isinstance(node, list):
        return [_strip_descriptions(v) for v in node]
    return node


def main() -> None:
    schemas = {f"{api}/{kind}": _strip_descriptions(model.model_json_schema(by_alias=True, mode="validation")) for (api, kind), model in KINDS.items()}
    doc = {"source": f"kubernetes=={metadata.version('kubernetes')} (Python client models, model_json_schema)", "kinds": schemas}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"{OUT}: {OUT.stat().st_size:,} bytes, {len(schemas)} kinds")


if __name__ == "__main__":
    main()
