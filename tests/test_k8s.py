"""The Kubernetes manifests under k8s/: each valid for its kind (JSON Schemas exported from the
official client's models into k8s/schema/kinds.json by scripts/k8s_schema.py; the models
themselves too, where the ``kubernetes`` package is installed), and wired together: the
process count, the coordinator's DNS name and port, the process id from the completion index,
the curriculum and the run folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from defoneos_mava.curriculum.schema import load_curriculum
from defoneos_mava.distributed import ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "k8s"
SCHEMA = json.loads((K8S / "schema" / "kinds.json").read_text())
COMPLETION_INDEX = "metadata.annotations['batch.kubernetes.io/job-completion-index']"

# -- a validator for the JSON Schema keywords the exported schemas use ---------------------------

TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}
# Keywords that constrain a value, and those that only annotate it. The test below fails if a
# regenerated schema brings a keyword this validator would silently ignore.
CHECKED = {"$ref", "anyOf", "type", "properties", "required", "additionalProperties", "items"}
ANNOTATIONS = {"$defs", "default", "format", "readOnly"}


def schema_errors(value, schema: dict, defs: dict, path: str = "") -> list[str]:
    """Every way ``value`` breaks ``schema`` (empty: valid)."""
    if "$ref" in schema:
        return schema_errors(value, defs[schema["$ref"].rsplit("/", 1)[1]], defs, path)
    if "anyOf" in schema:
        tries = [schema_errors(value, option, defs, path) for option in schema["anyOf"]]
        return [] if any(not t for t in tries) else min(tries, key=len)
    kind = schema.get("type")
    if kind is not None and not TYPES[kind](value):
        return [f"{path or '.'}: expected {kind}, got {type(value).__name__} {value!r}"]
    errors: list[str] = []
    if isinstance(value, dict):
        fields, extra = schema.get("properties", {}), schema.get("additionalProperties", True)
        errors += [f"{path}.{name}: required" for name in schema.get("required", []) if name not in value]
        for name, item in value.items():
            if name in fields:
                errors += schema_errors(item, fields[name], defs, f"{path}.{name}")
            elif extra is False:
                errors.append(f"{path}.{name}: unknown field")
            elif isinstance(extra, dict):
                errors += schema_errors(item, extra, defs, f"{path}.{name}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            errors += schema_errors(item, schema["items"], defs, f"{path}[{i}]")
    return errors


def manifest_errors(doc: dict) -> list[str]:
    key = f"{doc.get('apiVersion')}/{doc.get('kind')}"
    if key not in SCHEMA["kinds"]:
        return [f"no schema for {key} (k8s/schema/kinds.json has {sorted(SCHEMA['kinds'])})"]
    schema = SCHEMA["kinds"][key]
    return schema_errors(doc, schema, schema.get("$defs", {}))


def manifests() -> dict[str, dict]:
    """kind -> document, over every file under k8s/ (one document each)."""
    docs = {}
    for path in sorted(K8S.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            assert doc["kind"] not in docs, f"two {doc['kind']}s"
            docs[doc["kind"]] = doc
    return docs


# -- validity ------------------------------------------------------------------------------------


def test_the_schema_file_uses_only_keywords_the_validator_checks():
    seen: set[str] = set()

    def walk(node, names: bool = False) -> None:
        if isinstance(node, dict):
            if not names:
                seen.update(node)
            for k, v in node.items():
                walk(v, names=k in ("properties", "$defs") and not names)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    for schema in SCHEMA["kinds"].values():
        walk(schema)
    assert seen <= CHECKED | ANNOTATIONS, seen - CHECKED - ANNOTATIONS


def test_every_manifest_is_valid_for_its_kind():
    docs = manifests()
    assert set(docs) == {"Job", "Service", "ConfigMap", "PersistentVolumeClaim"}
    for kind, doc in docs.items():
        assert manifest_errors(doc) == [], kind


def test_the_validator_catches_unknown_fields_wrong_types_and_missing_fields():
    job = manifests()["Job"]
    typo = {**job, "spec": {**job["spec"], "completionMod": "Indexed"}}
    assert manifest_errors(typo) == [".spec.completionMod: unknown field"]
    wrong = {**job, "spec": {**job["spec"], "completions": "2"}}
    assert any("completions: expected integer" in e for e in manifest_errors(wrong))
    pod = job["spec"]["template"]["spec"]
    nameless = [{k: v for k, v in pod["containers"][0].items() if k != "name"}]
    missing = {**job, "spec": {**job["spec"], "template": {**job["spec"]["template"], "spec": {**pod, "containers": nameless}}}}
    assert ".spec.template.spec.containers[0].name: required" in manifest_errors(missing)


def test_the_manifests_load_as_the_official_client_models():
    models = pytest.importorskip("kubernetes.client.models", reason="the kubernetes package is not installed (pip install kubernetes==37.0.3 to check against its models too)")
    classes = {"Job": models.V1Job, "Service": models.V1Service, "ConfigMap": models.V1ConfigMap, "PersistentVolumeClaim": models.V1PersistentVolumeClaim}
    for kind, doc in manifests().items():
        classes[kind].model_validate(doc)  # raises on an unknown field or a wrong type


# -- wiring ----------------------------------------------------------------------------------------


def _container(job: dict) -> dict:
    (container,) = job["spec"]["template"]["spec"]["containers"]
    return container


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container["env"]}


def _args(container: dict) -> dict[str, str]:
    return dict(a.removeprefix("--").split("=", 1) for a in container["args"] if "=" in a)


def test_one_process_per_host_with_its_gpus_and_the_id_from_the_completion_index():
    job = manifests()["Job"]
    spec, container = job["spec"], _container(job)
    env = _env(container)
    assert spec["completionMode"] == "Indexed" and spec["completions"] == spec["parallelism"] == int(env[ENV_NUM_PROCESSES]["value"])
    assert env[ENV_PROCESS_ID]["valueFrom"]["fieldRef"]["fieldPath"] == COMPLETION_INDEX
    assert int(container["resources"]["limits"]["nvidia.com/gpu"]) >= 1
    assert container["command"][-1] == "defoneos_mava.train" and "--distributed" in container["args"]
    # A lost process cannot be replaced mid-run (the others would wait for it): no retries.
    assert spec["backoffLimit"] == 0 and spec["template"]["spec"]["restartPolicy"] == "Never"


def test_the_coordinator_is_process_0_behind_the_headless_service():
    docs = manifests()
    job, service = docs["Job"], docs["Service"]
    pod = job["spec"]["template"]
    host, port = _env(_container(job))[ENV_COORDINATOR]["value"].rsplit(":", 1)
    # An indexed Job's pod i is named <job>-<i>; with the Service as its subdomain it resolves as
    # <job>-<i>.<service>.
    assert host == f"{job['metadata']['name']}-0.{service['metadata']['name']}"
    assert pod["spec"]["subdomain"] == service["metadata"]["name"]
    assert service["spec"]["clusterIP"] == "None" and service["spec"]["publishNotReadyAddresses"] is True
    assert all(pod["metadata"]["labels"].get(k) == v for k, v in service["spec"]["selector"].items())
    assert int(port) in {p["port"] for p in service["spec"]["ports"]}
    assert int(port) in {p["containerPort"] for p in _container(job)["ports"]}


def test_the_curriculum_and_the_run_folder_are_mounted_where_the_command_looks():
    docs = manifests()
    job, config, claim = docs["Job"], docs["ConfigMap"], docs["PersistentVolumeClaim"]
    container, volumes = _container(job), {v["name"]: v for v in job["spec"]["template"]["spec"]["volumes"]}
    mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
    args = _args(container)

    curriculum = Path(args["curriculum"])
    volume = volumes[mounts[str(curriculum.parent)]]
    assert volume["configMap"]["name"] == config["metadata"]["name"]
    text = config["data"][curriculum.name]
    assert text == (ROOT / "curricula" / "counter-drone-v1.yaml").read_text()  # the shipped file, verbatim
    assert load_curriculum(ROOT / "curricula" / "counter-drone-v1.yaml").name == Path(args["output"]).name

    runs = Path(args["output"]).parent
    assert volumes[mounts[str(runs)]]["persistentVolumeClaim"]["claimName"] == claim["metadata"]["name"]
    # Every pod mounts the claim (one pod template), though only process 0 writes to it.
    assert "ReadWriteMany" in claim["spec"]["accessModes"]
