"""JSON-schema validation of every rendered object, with the schemas the Kubernetes API server itself would use.

* ``ray.io/v1`` RayCluster and RayJob: the ``openAPIV3Schema`` of the CRD files of KubeRay ``KUBERAY_VERSION``
  (the operator the manifests target: Ray token auth, ``authOptions.mode: token``, needs KubeRay >= 1.5.1).
  The files are not part of the repository (``infra/schemas/README.md``): ``find_crds`` looks for them in
  ``crd_dirs()``, and each must be that release's (``CRDS``: the file's sha256, or for a ``kubectl get crd``
  export the sha256 of its v1 schema), so another release is never used by mistake. The schema is applied as
  the API server applies a structural schema under ``kubectl apply`` (field validation Strict): an unknown field
  is an error unless the schema preserves unknown fields, ``nullable`` admits null, and ``metadata`` is the core
  ObjectMeta. CEL rules (``x-kubernetes-validations``) are not evaluated; none of the fields that carry them is
  used here. Without the files (``Schemas(None)``) RayCluster / RayJob objects are not validated at all:
  ``unvalidated()`` says so and the checker reports it (``crd-schemas``), never silently.
* Every built-in kind (PersistentVolumeClaim, ConfigMap, Service, ...): the ``K8S_SCHEMA_SET`` JSON-schema set
  shipped by the ``kubernetes-validate`` package (generated from the Kubernetes OpenAPI; "strict": unknown fields
  are errors). Kubernetes 1.32 is the minor of the kubectl this project's machine image ships.
Any other kind is an error, never passed unchecked.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.resources
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import yaml
from referencing import Registry, Resource

from infra.render import SAFE_LOADER, ToolMissing

KUBERAY_VERSION = "1.5.1"

@dataclass(frozen=True)
class Crd:
    file: str  # of ray-operator/config/crd/bases at tag v1.5.1 (also the name of a `kubectl get crd` export)
    sha256: str  # of that file
    schema_sha256: str  # of its v1 openAPIV3Schema as canonical JSON (``schema_digest``): what an export must have


CRDS = {
    "RayCluster": Crd("ray.io_rayclusters.yaml", "9b5ada939fdfd0edb5a6cf48f24a63bd792254c264967dd0930155a3941c2557",
                      "be3494fd493fb8b1d229779fc60f1a7a8a198c81da264c042b08145646a37caf"),
    "RayJob": Crd("ray.io_rayjobs.yaml", "7825ddddb04eb775d6cf6c2fd4ad4d8eeff3cb7122dac95218ca1525fd85c91f",
                  "9546de8f42813c66c479df84e31abff5dfe6d97b9cdfbd17abcb502cf055c1f5"),
}
CRDS_ENV = "MOBILEWAM_KUBERAY_CRDS"  # a folder holding both files (as --crds DIR)
K8S_SCHEMA_SET = "v1.32.0-local-strict"
_OBJECT_META = "https://kubernetes.io/api/_definitions.json#/$defs/io.k8s.apimachinery.pkg.apis.meta.v1.ObjectMeta"


@dataclass(frozen=True)
class SchemaError:
    path: tuple[str | int, ...]  # where in the object
    message: str

    @property
    def where(self) -> str:  # spec.workerGroupSpecs[1].rayStartParams.num-gpus
        return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in self.path).lstrip(".") or "(object)"


def crd_dirs(repo_root: Path, explicit: Path | str | None = None) -> list[Path]:
    """Where the KubeRay CRD files are looked for: only ``explicit`` (``--crds DIR``), else only ``$CRDS_ENV``,
    else the checkout's ``infra/schemas/`` and a ``shared/schemas/`` inside or beside the checkout."""
    explicit = explicit or os.environ.get(CRDS_ENV)
    if explicit:
        return [Path(explicit)]
    sub = Path("schemas") / f"kuberay-v{KUBERAY_VERSION}"
    return [repo_root / "infra" / sub, repo_root / "shared" / sub, repo_root.parent / "shared" / sub]


def find_crds(dirs: list[Path]) -> Path | None:
    """The first folder of ``dirs`` that holds both CRD files (never half from one and half from another)."""
    return next((d for d in dirs if all((d / c.file).is_file() for c in CRDS.values())), None)


def schema_digest(crd: dict) -> str:
    """sha256 of a CRD's v1 openAPIV3Schema as canonical JSON: equal for the release file and a cluster's
    ``kubectl get crd -o yaml`` export of it (which adds metadata and status, and orders keys its own way)."""
    schema = next(v for v in crd["spec"]["versions"] if v["name"] == "v1")["schema"]["openAPIV3Schema"]
    text = json.dumps(schema, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode()).hexdigest()


def load_crd(path: Path, crd: Crd) -> dict:
    """The CRD object in ``path``; ToolMissing unless it is KubeRay v``KUBERAY_VERSION``'s (file sha256, or for
    an export the schema digest)."""
    raw = path.read_bytes()
    try:
        obj = yaml.load(raw, Loader=SAFE_LOADER)
        if hashlib.sha256(raw).hexdigest() == crd.sha256 or schema_digest(obj) == crd.schema_sha256:
            return obj
    except (yaml.YAMLError, KeyError, TypeError, StopIteration) as e:
        raise ToolMissing(f"{path} is not a CRD with a v1 schema ({type(e).__name__}: {e}); "
                          "see infra/schemas/README.md") from e
    raise ToolMissing(f"{path} is not KubeRay v{KUBERAY_VERSION}'s {crd.file} (neither its sha256 nor the sha256 "
                      "of its v1 schema matches); see infra/schemas/README.md")


def structural(node: Any) -> Any:
    """An openAPI v3 structural schema as JSON Schema with the API server's strict field validation."""
    if isinstance(node, list):
        return [structural(v) for v in node]
    if not isinstance(node, dict):
        return node
    out = {k: structural(v) for k, v in node.items()}
    if "properties" in out and "additionalProperties" not in out \
            and not out.get("x-kubernetes-preserve-unknown-fields"):
        out["additionalProperties"] = False
    if out.pop("nullable", False) and "type" in out:
        out["type"] = [out["type"], "null"]
    return out


class Schemas:
    """Validators by (apiVersion, kind), built once per process (the CRD files take ~0.7 s to load).
    ``crd_dir`` None: no CRD schemas, RayCluster / RayJob are ``unvalidated()`` (not an error here: the checker
    reports it once, ``crd-schemas``)."""

    def __init__(self, crd_dir: Path | None):
        self.crd_dir = crd_dir
        try:
            self._k8s = importlib.resources.files("kubernetes_validate") / "kubernetes-json-schema" / K8S_SCHEMA_SET
            defs = json.loads((self._k8s / "_definitions.json").read_text())
        except (ModuleNotFoundError, FileNotFoundError) as e:
            raise ToolMissing(f"the Kubernetes schema set {K8S_SCHEMA_SET} of the kubernetes-validate package is "
                              f"missing ({type(e).__name__}: {e}): pip install -e '.[infra]'") from e
        self._registry = Resource.from_contents(defs) @ Registry()
        self._validators: dict[tuple[str, str], Any] = {}

    def unvalidated(self, data: dict) -> bool:
        """A KubeRay object that no schema checks because the CRD files are absent."""
        return self.crd_dir is None and data.get("apiVersion") == "ray.io/v1" and data.get("kind") in CRDS

    def validator(self, api_version: str, kind: str) -> Any | None:
        key = (api_version, kind)
        if key not in self._validators:
            crd = api_version == "ray.io/v1" and kind in CRDS
            schema = self._crd(kind) if crd else self._builtin(api_version, kind)
            self._validators[key] = None if schema is None else \
                jsonschema.Draft202012Validator(schema, registry=self._registry)
        return self._validators[key]

    def _crd(self, kind: str) -> dict:
        if self.crd_dir is None:
            raise ValueError(f"no KubeRay CRD schemas loaded: {kind} cannot be validated (check unvalidated())")
        crd = load_crd(self.crd_dir / CRDS[kind].file, CRDS[kind])
        schema = structural(next(v for v in crd["spec"]["versions"] if v["name"] == "v1")["schema"]["openAPIV3Schema"])
        schema["properties"]["metadata"] = {"$ref": _OBJECT_META}
        return schema

    def _builtin(self, api_version: str, kind: str) -> dict | None:
        group = re.sub(r"^([^./]*)(?:\.[^/]*)?/", r"\1-", api_version)  # rbac.authorization.k8s.io/v1 -> rbac-v1
        f = self._k8s / f"{kind.lower()}-{group}.json"
        return json.loads(f.read_text()) if f.is_file() else None

    def errors(self, data: dict) -> list[SchemaError]:
        """Everything the schema of ``data``'s kind rejects (an object without a schema is one error)."""
        meta = data.get("metadata")
        if not data.get("apiVersion") or not data.get("kind") or not isinstance(meta, dict) or not meta.get("name"):
            return [SchemaError((), "needs apiVersion, kind and metadata.name")]
        if self.unvalidated(data):
            return []
        v = self.validator(str(data["apiVersion"]), str(data["kind"]))
        if v is None:
            return [SchemaError(("kind",), f"no schema for {data['apiVersion']} {data['kind']}: neither a Kubernetes "
                                           f"{K8S_SCHEMA_SET.split('-')[0]} kind nor a KubeRay v{KUBERAY_VERSION} CRD")]
        return [SchemaError(tuple(e.absolute_path), e.message) for e in v.iter_errors(data)]


@functools.lru_cache(maxsize=4)
def schemas_for(crd_dir: Path | None) -> Schemas:
    return Schemas(crd_dir)
