"""Check the KubeRay manifests (base + every overlay) and the image definition; exit 1 on any problem.

    python -m infra.check_manifests                      # infra/k8s/base, infra/k8s/overlays/*, the Dockerfile
    python -m infra.check_manifests PATH [PATH ...]      # a kustomization dir, a dir of YAML files, or a file
    python -m infra.check_manifests --crds DIR           # the KubeRay CRD files are in DIR (or $MOBILEWAM_KUBERAY_CRDS)
    python -m infra.check_manifests --no-crd-schemas     # project rules + core schemas only (a warning says so)

Each path is rendered by the real kustomize (``kubectl kustomize``, ``infra/render.py``) and every object is
validated against its schema (``infra/schemas.py``: the KubeRay CRDs' openAPI schemas, the core Kubernetes JSON
schemas); a schema error gets the code of the rule its field belongs to (``SCHEMA_CODES``), else ``schema``.
Objects the schema accepts are then held to this project's own rules, which no schema can express:
  * one Ray version (``RAY_VERSION``) and one image tag (the Dockerfile's IMAGE_TAG) everywhere; token auth on;
    non-root pods;
  * every container has cpu + memory requests and limits, requests <= limits, GPU requests == limits;
  * rayStartParams agree with the container (num-cpus <= cpu limit, num-gpus == GPU limit, memory <= memory
    limit, ``resources`` is a JSON map); the cpu / gpu worker groups have their role (GPUs only on gpu groups,
    the custom pool resource, the Vulkan ICD of the node type); minReplicas <= replicas <= maxReplicas;
  * volume mounts name declared volumes, claims name a ReadWriteMany PersistentVolumeClaim of the set;
  * RayJobs: ``python -m jobs.NAME ARGS`` names a job module whose ``build_parser()`` accepts ARGS,
    absolute paths in ARGS sit on a volume every Ray pod mounts, shutdownAfterJobFinishes /
    activeDeadlineSeconds / backoffLimit / ttlSecondsAfterFinished are set, runtimeEnvYAML equals
    jobs/runtime_env.cluster.yaml, entrypoint resources fit one node and the annotated worker bundles
    (``mobilewam.dev/workers`` x ``mobilewam.dev/worker-resources``) fit the groups' maximum size.
A job module listed in ``--pending`` that does not exist yet, or has no ``build_parser()`` yet, is a warning
(its arguments are then not checked), not an error. Without kubectl or the kubernetes-validate schemas nothing
is checked: one line says what is missing, exit 1. Without the KubeRay CRD files (they are not in the repository:
``infra/schemas/README.md``) everything else is still checked, and one ``crd-schemas`` error says RayCluster /
RayJob structure was NOT validated (exit 1: an incomplete check is not OK); ``--no-crd-schemas`` checks without
them on purpose and makes that line a warning.
"""
from __future__ import annotations

import argparse
import contextlib
import difflib
import functools
import importlib
import io
import json
import math
import re
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

try:
    from kubernetes.utils import parse_quantity
except ModuleNotFoundError as e:  # the `infra` extra of pyproject.toml
    raise ImportError("infra.check_manifests needs the `kubernetes` package: pip install -e '.[infra]'") from e

if __package__ in (None, ""):  # run as a script (python infra/check_manifests.py): make `infra` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from infra import render as rd  # noqa: E402
from infra import schemas as sc  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
RAY_VERSION = "2.61.0"
# The Ray resources jobs pin work with: a copy of mobilewam.runtime.cluster.POOL_RESOURCES (the checker could import
# it from the core; kept local for now, a test keeps the two equal).
POOL_RESOURCES = {"cpu": "mobilewam_cpu", "gpu": "mobilewam_gpu"}
VULKAN_ICD = {"cpu": "lvp_icd", "gpu": "nvidia_icd"}
GPU_KEY = "nvidia.com/gpu"
JOB_MODULES = ("gen_sim", "convert_bags", "train", "evaluate", "eval_sweep")  # one RayJob each
ANN_WORKERS, ANN_RESOURCES = "mobilewam.dev/workers", "mobilewam.dev/worker-resources"
# A schema error takes the code of the outermost field of its path named here (the rule that field belongs to).
SCHEMA_CODES = {
    "rayStartParams": "ray-start-params", "resources": "resources", "rayVersion": "ray-version", "authOptions": "auth",
    "minReplicas": "replicas", "replicas": "replicas", "maxReplicas": "replicas", "image": "image-tag",
    "activeDeadlineSeconds": "rayjob-lifecycle", "backoffLimit": "rayjob-lifecycle",
    "ttlSecondsAfterFinished": "rayjob-lifecycle", "shutdownAfterJobFinishes": "rayjob-lifecycle",
    "entrypoint": "entrypoint", "entrypointNumCpus": "entrypoint-resources",
    "entrypointNumGpus": "entrypoint-resources", "entrypointResources": "entrypoint-resources",
    "runtimeEnvYAML": "runtime-env",
}


@dataclass(frozen=True)
class Problem:
    source: str  # file(s) the object came from
    where: str  # object and field
    code: str  # stable id (tests match on it)
    message: str
    severity: str = "error"  # error | warning

    def __str__(self) -> str:  # where and source may be "" (a problem of the whole run, as crd-schemas)
        src = self.source.replace(str(REPO_ROOT) + "/", "")
        where = f"{self.where}: " if self.where else ""
        return f"{self.severity.upper()} [{self.code}] {where}{self.message}" + (f"\n    in {src}" if src else "")


@dataclass
class Context:
    repo_root: Path = REPO_ROOT
    ray_version: str = RAY_VERSION
    image_tag: str | None = None  # from the Dockerfile
    runtime_env: dict | None = None  # jobs/runtime_env.cluster.yaml
    pending: frozenset[str] = frozenset()
    crd_dir: Path | None = None  # the KubeRay CRD files; None: RayCluster / RayJob structure not validated
    crd_dirs: tuple[Path, ...] = ()  # where they were looked for; () when not looked for (--no-crd-schemas)


def default_context(repo_root: Path = REPO_ROOT, pending: Iterable[str] = (), crds: Path | None = None,
                    crd_schemas: bool = True) -> Context:
    """The repository's settings; the CRD files from ``crds`` / ``$MOBILEWAM_KUBERAY_CRDS`` / the usual folders
    (``schemas.crd_dirs``), or none with ``crd_schemas=False``."""
    ctx = Context(repo_root=repo_root, pending=frozenset(pending))
    if crd_schemas:
        ctx.crd_dirs = tuple(sc.crd_dirs(repo_root, crds))
        ctx.crd_dir = sc.find_crds(list(ctx.crd_dirs))
    ctx.image_tag = dockerfile_args(repo_root / "infra/docker/Dockerfile").get("IMAGE_TAG")
    env_file = repo_root / "jobs/runtime_env.cluster.yaml"
    if env_file.is_file():
        ctx.runtime_env = yaml.safe_load(env_file.read_text())
    return ctx


def quantity(value: Any) -> float:
    """A Kubernetes quantity ("500m", 4, "64Gi") as a float (the schema has already checked its form)."""
    return float(parse_quantity(value))


def ray_resources_param(value: str) -> dict[str, float]:
    """rayStartParams ``resources``: a JSON map, usually quoted once more ('"{\\"a\\": 1}"')."""
    s = value.strip()
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "\"'":
        s = s[1:-1].replace('\\"', '"')
    d = json.loads(s)
    if not isinstance(d, dict) or not all(isinstance(v, (int, float)) for v in d.values()):
        raise ValueError("must be a JSON map of resource name -> number")
    return {str(k): float(v) for k, v in d.items()}


def crd_problem(ctx: Context) -> Problem | None:
    """The one line saying RayCluster / RayJob structure was not validated (None when it was): an error when
    the CRD files were looked for and not found, a warning when left out on purpose (``crd_schemas=False``)."""
    if ctx.crd_dir is not None:
        return None
    tail = "RayCluster/RayJob structure NOT validated; see infra/schemas/README.md"
    if not ctx.crd_dirs:
        return Problem("", "", "crd-schemas",
                       f"KubeRay CRD schemas not used (--no-crd-schemas): {tail}", "warning")
    files = " + ".join(c.file for c in sc.CRDS.values())
    return Problem("", "", "crd-schemas",
                   f"KubeRay CRD schemas not found (looked in {', '.join(map(str, ctx.crd_dirs))} for {files}): "
                   f"{tail}")


def schema_code(path: tuple[str | int, ...]) -> str:
    return next((SCHEMA_CODES[p] for p in path if isinstance(p, str) and p in SCHEMA_CODES), "schema")


# ------------------------------------------------------------------------------------------ policy rules
@dataclass
class _Checker:
    """The project's rules. They read the fields the schemas require directly (``g["minReplicas"]``)."""

    ctx: Context
    problems: list[Problem] = field(default_factory=list)
    images: dict[str, str] = field(default_factory=dict)  # image -> first place seen
    claims: set[str] = field(default_factory=set)  # RWX PVC names of the set
    source: str = ""

    def add(self, where: str, code: str, message: str, severity: str = "error") -> None:
        self.problems.append(Problem(self.source, where, code, message, severity))

    # -- containers -------------------------------------------------------------------------------
    def container(self, c: dict, where: str) -> dict[str, dict[str, float]]:
        """Checks image and resources; returns {"requests": {...}, "limits": {...}} as floats."""
        where = f"{where} container {c['name']}"
        image = c.get("image", "")
        self.images.setdefault(image, where)
        name, _, digest = image.partition("@")  # repo[:tag][@sha256:...]: a digest pins the image by content
        tag = name.rpartition(":")[2] if ":" in name.rpartition("/")[2] else ""
        if not image:
            self.add(where, "image-tag", "no image")
        elif digest and not re.fullmatch(r"sha256:[0-9a-f]{64}", digest):
            self.add(where, "image-tag", f"image {image!r}: digest {digest!r} is not sha256:<64 hex>")
        elif self.ctx.image_tag and not digest and tag != self.ctx.image_tag:
            self.add(where, "image-tag", f"image {image!r} does not use the project tag "
                                         f"{self.ctx.image_tag!r} (infra/docker/Dockerfile IMAGE_TAG)")
        res = c.get("resources") or {}
        out = {kind: {k: quantity(v) for k, v in (res.get(kind) or {}).items()} for kind in ("requests", "limits")}
        for kind in ("requests", "limits"):
            for key in ("cpu", "memory"):
                if key not in out[kind]:
                    self.add(where, "resources-missing", f"no explicit {kind}.{key}")
        self._requests_within_limits(res, out, where)
        if out["requests"].get(GPU_KEY, out["limits"].get(GPU_KEY)) != out["limits"].get(GPU_KEY):
            self.add(where, "gpu-request-limit", f"{GPU_KEY} requests must equal limits (Kubernetes rule)")
        return out

    def _requests_within_limits(self, res: dict, out: dict[str, dict[str, float]], where: str) -> None:
        for key, req in out["requests"].items():
            lim = out["limits"].get(key)
            if lim is not None and req > lim + 1e-9:
                self.add(where, "requests-exceed-limits",
                         f"requests.{key} {res['requests'][key]} > limits.{key} {res['limits'][key]}")

    def pod(self, template: dict, where: str) -> tuple[dict, dict[str, dict[str, float]], list[str]]:
        """Checks a pod template; returns (first container, its resources, its shared mount paths)."""
        spec = template.get("spec") or {}
        sc = spec.get("securityContext") or {}
        if not sc.get("runAsNonRoot") or sc.get("runAsUser") == 0:
            self.add(where, "non-root", "pod securityContext must set runAsNonRoot: true (and not runAsUser 0)")
        volumes = {v["name"]: v for v in spec.get("volumes") or []}
        for v in volumes.values():
            claim = (v.get("persistentVolumeClaim") or {}).get("claimName")
            if claim is not None and claim not in self.claims:
                self.add(where, "volume", f"volume {v['name']!r} claims {claim!r}, which is not a "
                                          f"ReadWriteMany PersistentVolumeClaim of this set {sorted(self.claims)}")
        shared: list[str] = []
        resources: dict[str, dict[str, float]] = {}
        for i, c in enumerate(spec["containers"]):
            r = self.container(c, where)
            resources = resources or r
            for m in c.get("volumeMounts") or []:
                vol = volumes.get(m["name"])
                if vol is None:
                    self.add(f"{where} container {c['name']}", "volume",
                             f"volumeMount {m['name']!r} names no volume of the pod")
                elif i == 0 and "persistentVolumeClaim" in vol:
                    shared.append(m["mountPath"].rstrip("/"))
        return spec["containers"][0], resources, shared

    # -- clusters ---------------------------------------------------------------------------------
    def cluster(self, spec: dict, where: str) -> dict:
        """Checks a RayCluster spec; returns {"groups": [...], "head": node, "shared": mounts}."""
        if spec.get("rayVersion") != self.ctx.ray_version:
            self.add(where, "ray-version", f"rayVersion {spec.get('rayVersion')!r} != {self.ctx.ray_version!r}")
        if (spec.get("authOptions") or {}).get("mode") != "token":
            self.add(where, "auth", "set authOptions.mode: token (Ray 2.61 requires a token on every node; "
                                    "KubeRay then creates and injects it)")
        auto = (spec.get("autoscalerOptions") or {}).get("resources")
        if spec.get("enableInTreeAutoscaling") and auto:
            out = {k: {n: quantity(v) for n, v in (auto.get(k) or {}).items()} for k in ("requests", "limits")}
            self._requests_within_limits(auto, out, f"{where} autoscaler")
        info: dict[str, Any] = {"groups": []}
        info["head"], mounts = self.group(spec["headGroupSpec"], f"{where} head", role=None)
        shared_sets = [set(mounts)]
        names = set()
        for g in spec.get("workerGroupSpecs") or []:
            name = g["groupName"]
            gw = f"{where} workerGroup {name}"
            if name in names:
                self.add(gw, "structure", "duplicate groupName")
            names.add(name)
            role = "gpu" if "gpu" in name else "cpu" if "cpu" in name else None
            node, mounts = self.group(g, gw, role)
            shared_sets.append(set(mounts))
            lo, n, hi = g["minReplicas"], g.get("replicas", 0), g["maxReplicas"]
            if not lo <= n <= hi:
                self.add(gw, "replicas", f"need minReplicas {lo} <= replicas {n} <= maxReplicas {hi}")
            info["groups"].append({"name": name, "node": node, "max": hi})
        info["shared"] = sorted(set.intersection(*shared_sets))
        return info

    def group(self, g: dict, where: str, role: str | None) -> tuple[dict[str, float], list[str]]:
        """Checks one head/worker group; returns (its Ray node resources, shared mount paths)."""
        c, res, shared = self.pod(g["template"], where)
        lim = {**res["requests"], **res["limits"]}
        params = g.get("rayStartParams") or {}
        known = ray_start_options()
        for key in sorted(params):
            if known and key not in known:  # KubeRay passes each as `ray start --KEY=VALUE`: Ray would not start
                near = difflib.get_close_matches(key, sorted(known), n=1)
                self.add(where, "ray-start-params", f"rayStartParams.{key} is not a `ray start` option"
                                                    + (f" (did you mean {near[0]!r}?)" if near else ""))
        node = {"CPU": lim.get("cpu", 0.0), "GPU": lim.get(GPU_KEY, 0.0)}
        checks = (("num-cpus", "CPU", "cpu", "<="), ("num-gpus", "GPU", GPU_KEY, "=="),
                  ("memory", None, "memory", "<="))
        for param, ray_key, k8s_key, rel in checks:
            if param not in params:
                continue
            try:
                val = quantity(params[param]) if param == "memory" else float(params[param])
            except ValueError:
                self.add(where, "ray-start-params", f"rayStartParams.{param} {params[param]!r} is not a number")
                continue
            have = lim.get(k8s_key, 0.0)
            if (rel == "<=" and val > have + 1e-9) or (rel == "==" and abs(val - have) > 1e-9):
                self.add(where, "ray-start-params", f"rayStartParams.{param} {params[param]} must be {rel} the "
                                                    f"container's {k8s_key} limit {have:g}")
            if ray_key:
                node[ray_key] = val
        if "resources" in params:
            try:
                node.update(ray_resources_param(params["resources"]))
            except ValueError as e:
                self.add(where, "ray-start-params", f"rayStartParams.resources: {e}")
        if role is not None:
            self._role(where, role, node, c)
        return node, shared

    def _role(self, where: str, role: str, node: dict[str, float], c: dict) -> None:
        if role == "gpu" and node.get("GPU", 0) <= 0:
            self.add(where, "worker-group-role", f"a gpu group needs {GPU_KEY} limits > 0")
        if role == "cpu" and node.get("GPU", 0) > 0:
            self.add(where, "worker-group-role", "a cpu group must not request GPUs")
        if node.get(POOL_RESOURCES[role], 0) <= 0:
            self.add(where, "worker-group-role", f"advertise the custom Ray resource {POOL_RESOURCES[role]!r} "
                                                 "in rayStartParams.resources (jobs pin work to it)")
        icd = {e["name"]: e.get("value", "") for e in c.get("env") or []}.get("VK_ICD_FILENAMES", "")
        if VULKAN_ICD[role] not in icd:
            self.add(where, "vulkan-icd", f"set env VK_ICD_FILENAMES to the {VULKAN_ICD[role]} JSON so SAPIEN "
                                          f"finds a Vulkan device (got {icd!r})")

    # -- RayJobs ----------------------------------------------------------------------------------
    def rayjob(self, doc: dict, where: str) -> None:
        spec = doc.get("spec") or {}
        for key, lo in (("activeDeadlineSeconds", 1), ("backoffLimit", 0), ("ttlSecondsAfterFinished", 0)):
            if spec.get(key) is None or spec[key] < lo:
                self.add(where, "rayjob-lifecycle", f"spec.{key} must be set to an integer >= {lo}, "
                                                    f"got {spec.get(key)!r}")
        if spec.get("shutdownAfterJobFinishes") is not True:
            self.add(where, "rayjob-lifecycle", "spec.shutdownAfterJobFinishes must be true")
        if "rayClusterSpec" not in spec:
            self.add(where, "structure", "RayJobs here create their own cluster: spec.rayClusterSpec is missing")
            return
        info = self.cluster(spec["rayClusterSpec"], f"{where} rayClusterSpec")
        submitter_mounts: list[str] = []
        if "submitterPodTemplate" in spec:
            _, _, submitter_mounts = self.pod(spec["submitterPodTemplate"], f"{where} submitter")
        self._runtime_env(spec, where)
        self._parsed = None
        argv = self._entrypoint(spec.get("entrypoint", ""), where)
        if argv is not None:
            self._storage_paths(argv, info["shared"], where)
            for tok in argv:  # the submitter's shell expands globs: it must see the files
                if any(ch in tok for ch in "*?[") and tok.startswith("/") and \
                        not any(tok.startswith(m + "/") for m in submitter_mounts if m):
                    self.add(where, "storage-path", f"glob {tok!r} expands in the submitter pod, which does not "
                                                    f"mount it (mounts: {submitter_mounts})")
        self._entrypoint_fit(spec, info, where)
        self._capacity(doc, info, where)
        self._workers_match(doc, where)

    def _workers_match(self, doc: dict, where: str) -> None:
        """The capacity check counts the annotation's workers: the entrypoint must ask for the same number."""
        ns, ann = self._parsed, doc["metadata"].get("annotations") or {}
        if ns is None or ANN_WORKERS not in ann:
            return
        asked = getattr(ns, "workers", None)
        for item in getattr(ns, "set", None) or []:  # jobs.train: --set parallel.workers=N says the same
            key, _, value = item.partition("=")
            if key.strip() == "parallel.workers":
                try:
                    via_set = int(value)
                except ValueError:
                    return
                if asked is not None and via_set != asked:
                    self.add(where, "entrypoint-args", f"--workers {asked} and --set parallel.workers={via_set} "
                                                       f"disagree (the job refuses them)")
                    return
                asked = via_set
        if asked is None:  # the job's default (1 worker, or the cluster's CPUs for evaluation)
            return
        try:
            annotated = int(ann[ANN_WORKERS])
        except ValueError:
            return  # _capacity reports a malformed annotation
        if asked != annotated:
            self.add(where, "capacity", f"the entrypoint asks for {asked} workers, annotation {ANN_WORKERS} says "
                                        f"{annotated}: the capacity check counts the annotation, so set it to "
                                        f"{asked}")

    def _runtime_env(self, spec: dict, where: str) -> None:
        text = spec.get("runtimeEnvYAML")
        if text is None:
            self.add(where, "runtime-env", "spec.runtimeEnvYAML missing (copy jobs/runtime_env.cluster.yaml)")
            return
        try:
            env = yaml.safe_load(text)
        except yaml.YAMLError as e:
            self.add(where, "runtime-env", f"runtimeEnvYAML is not valid YAML: {e}")
            return
        if self.ctx.runtime_env is not None and env != self.ctx.runtime_env:
            self.add(where, "runtime-env", "runtimeEnvYAML differs from jobs/runtime_env.cluster.yaml")

    def _entrypoint(self, entry: str, where: str) -> list[str] | None:
        try:
            argv = shlex.split(entry)
        except ValueError as e:
            self.add(where, "entrypoint", f"entrypoint does not parse as a shell command: {e}")
            return None
        if len(argv) < 3 or not re.fullmatch(r"python3?", argv[0]) or argv[1] != "-m" \
                or not re.fullmatch(r"jobs\.[a-z_][a-z0-9_]*", argv[2]):
            self.add(where, "entrypoint", f"entrypoint must be `python -m jobs.NAME ARGS`, got {entry!r}")
            return None
        name, args = argv[2].split(".", 1)[1], argv[3:]
        parser = _job_parser(self.ctx.repo_root, name)
        if isinstance(parser, str):
            missing = parser.endswith("does not exist")
            if name in self.ctx.pending and (missing or "no build_parser" in parser):
                self.add(where, "entrypoint-pending", f"{parser} (pending): its arguments are not checked yet",
                         "warning")
            else:
                self.add(where, "entrypoint-missing" if missing else "entrypoint-parser", parser)
            return args
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                self._parsed = parser.parse_args(args)
        except SystemExit:
            msg = err.getvalue().strip().splitlines()
            self.add(where, "entrypoint-args", f"jobs.{name} rejects {shlex.join(args)!r}: "
                                               f"{msg[-1] if msg else 'argparse error'}")
        return args

    def _storage_paths(self, argv: list[str], shared: list[str], where: str) -> None:
        seen = set()
        raw = [tok.split("=", 1)[1] if "=" in tok else tok for tok in argv]  # --opt=/path, /path, KEY=/path
        for value in raw:  # (a --set override such as init_world=/models/...)
            if value.startswith("/") and not any(value == m or value.startswith(m + "/") for m in shared if m):
                seen.add(value)
                self.add(where, "storage-path", f"path {value!r} is not on a volume every Ray pod mounts "
                                                f"(shared mounts: {shared}); use the shared volume or a URL")
        ns = self._parsed
        for name in PATH_ARGS if ns is not None else ():
            values = getattr(ns, name, None)
            for value in values if isinstance(values, list) else [values]:
                if isinstance(value, str) and "=" in value and name == "checkpoint":
                    value = value.split("=", 1)[1]  # NAME=PATH entries
                if name == "checkpoint" and value in REFERENCE_POLICIES:
                    continue  # a reference policy, not a path
                if not isinstance(value, str) or not value or "://" in value or value in seen:
                    continue
                if not value.startswith("/") or value not in raw and not any(
                        value == m or value.startswith(m + "/") for m in shared if m):  # made absolute by the job
                    self.add(where, "storage-path", f"{name} {value!r} is relative: it resolves inside the job's "
                                                    f"working-dir copy, which Ray deletes afterwards; give an "
                                                    f"absolute path on the shared volume or a URL")

    def _entrypoint_fit(self, spec: dict, info: dict, where: str) -> None:
        need = {"CPU": float(spec.get("entrypointNumCpus") or 0), "GPU": float(spec.get("entrypointNumGpus") or 0)}
        if spec.get("entrypointResources"):
            try:
                need.update(ray_resources_param(spec["entrypointResources"]))
            except ValueError as e:
                self.add(where, "entrypoint-resources", f"entrypointResources: {e}")
                return
        nodes = [info["head"]] + [g["node"] for g in info["groups"] if g["max"] > 0]
        if not any(_fits(need, n) for n in nodes):
            self.add(where, "entrypoint-resources", f"entrypoint needs {_fmt(need)}, which fits no node type")

    def _capacity(self, doc: dict, info: dict, where: str) -> None:
        ann = doc["metadata"].get("annotations") or {}
        if ANN_WORKERS not in ann and ANN_RESOURCES not in ann:
            return
        try:
            workers = int(ann.get(ANN_WORKERS, "1"))
            bundle = {str(k): float(v) for k, v in json.loads(ann.get(ANN_RESOURCES, "{}")).items()}
        except (ValueError, TypeError, AttributeError) as e:
            self.add(where, "capacity", f"annotations {ANN_WORKERS} / {ANN_RESOURCES} malformed: {e}")
            return
        per_group = {g["name"]: g["max"] * _per_node(bundle, g["node"]) for g in info["groups"]}
        total = sum(per_group.values())
        if total == 0:
            self.add(where, "capacity", f"a worker bundle {_fmt(bundle)} fits no worker group node")
        elif workers > total:
            self.add(where, "capacity", f"{workers} workers x {_fmt(bundle)} exceed the groups' maximum "
                                        f"({total} bundles: {per_group})")


def _fits(need: dict[str, float], node: dict[str, float]) -> bool:
    return all(node.get(k, 0.0) + 1e-9 >= v for k, v in need.items() if v > 0)


def _per_node(bundle: dict[str, float], node: dict[str, float]) -> int:
    counts = [math.floor(node.get(k, 0.0) / v + 1e-9) for k, v in bundle.items() if v > 0]
    return min(counts) if counts else 0


def _fmt(res: dict[str, float]) -> str:
    return "{" + ", ".join(f"{k}: {v:g}" for k, v in res.items() if v) + "}"


@functools.lru_cache(maxsize=1)
def ray_start_options() -> frozenset[str]:
    """The long options of the installed Ray's own ``ray start`` command (empty when Ray cannot be imported)."""
    try:
        from ray.scripts.scripts import start
    except Exception:  # noqa: BLE001 - no Ray here: the option names are not checked
        return frozenset()
    return frozenset(o[2:] for p in start.params for o in getattr(p, "opts", []) if o.startswith("--"))


REFERENCE_POLICIES = ("random", "expert")  # = pipeline.evaluate.policies.REFERENCE_SPECS (no import of it here)
# parsed entrypoint arguments that name storage (relative ones land in the job's deleted working-dir copy)
PATH_ARGS = ("out", "output", "data", "checkpoint", "report", "init_world", "resume_from", "sweep_file", "bags",
             "dir", "dataset_dir")
_PARSERS: dict[tuple[str, str], Any] = {}


def _job_parser(repo_root: Path, name: str) -> Any:
    """``jobs.NAME.build_parser()``'s result, or a message saying why there is none (imports nothing else)."""
    key = (str(repo_root), name)
    if key not in _PARSERS:
        if str(repo_root) not in sys.path:
            sys.path.insert(0, str(repo_root))
        try:
            module = importlib.import_module(f"jobs.{name}")
        except ModuleNotFoundError as e:
            _PARSERS[key] = f"jobs.{name} does not exist" if e.name == f"jobs.{name}" else \
                f"importing jobs.{name} failed: {type(e).__name__}: {e}"
        except Exception as e:  # report any import failure as a manifest problem, with its cause
            _PARSERS[key] = f"importing jobs.{name} failed: {type(e).__name__}: {e}"
        else:
            build = getattr(module, "build_parser", None)
            _PARSERS[key] = build() if callable(build) else \
                f"jobs.{name} exposes no build_parser() (needed to check the manifest's arguments)"
    return _PARSERS[key]


# ------------------------------------------------------------------------------------------ entry points
def check_docs(docs: list[rd.Doc], ctx: Context) -> list[Problem]:
    """Check one rendered set of objects (a kustomization's output, or the files of one directory): every
    schema error, then the project's rules. On an object its schema rejects the rules still run as far as
    they can (a warning says where they stopped), so one broken field does not hide the others. Without the
    CRD schemas (``ctx.crd_dir`` None) RayCluster / RayJob get the rules only (``crd_problem`` is the line the
    caller reports once; ``check_tree`` and ``main`` do), and a rule that stops at a missing field is an error."""
    ck = _Checker(ctx)
    schemas = sc.schemas_for(ctx.crd_dir)
    invalid: set[int] = set()
    for i, d in enumerate(docs):
        ck.source = d.source
        for e in schemas.errors(d.data):
            ck.add(f"{d.ident} {e.where}", schema_code(e.path), e.message)
            invalid.add(i)
    for i, d in enumerate(docs):
        if i not in invalid and d.kind == "PersistentVolumeClaim" \
                and "ReadWriteMany" in ((d.data.get("spec") or {}).get("accessModes") or []):
            ck.claims.add(d.name)
    for i, d in enumerate(docs):
        ck.source = d.source
        try:
            if d.kind == "RayCluster":
                ck.cluster(d.data.get("spec") or {}, d.ident)
            elif d.kind == "RayJob":
                ck.rayjob(d.data, d.ident)
            elif d.kind == "PersistentVolumeClaim" and d.name not in ck.claims:
                ck.add(d.ident, "volume", "the shared claim must be ReadWriteMany (every pod mounts it)")
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as e:
            if i in invalid:
                ck.add(d.ident, "schema", f"the project's rules stopped at a field the schema rejects "
                                          f"({type(e).__name__}: {e}); fix the errors above first", "warning")
            elif schemas.unvalidated(d.data):
                ck.add(d.ident, "structure", f"the project's rules stopped at a missing or malformed field "
                                             f"({type(e).__name__}: {e}); without the KubeRay CRD schemas its "
                                             "structure is not validated")
            else:
                raise  # a schema-valid object must never trip the rules: that is a bug here
    if len(ck.images) > 1:
        ck.source = "(whole set)"
        ck.add("images", "image-tag", f"more than one image in one set: {sorted(ck.images)}")
    return ck.problems


def check_path(path: Path, ctx: Context) -> list[Problem]:
    """Render ``path`` and check it: a kustomization dir is one set; another dir is the set of its YAML
    files, and each of its subdirectories is checked on its own (recursively); a file is one set.
    Raises ``render.ToolMissing`` when kubectl, the core schemas or a CRD file that is there but of another
    release is the problem (nothing can be checked then). Absent CRD files: see ``check_docs``."""
    path = Path(path)
    subsets: list[Problem] = []
    try:
        if path.is_dir() and rd.find_kustomization(path):
            docs = rd.render(path)
        elif path.is_dir():
            for sub in sorted(p for p in path.iterdir() if p.is_dir()):
                subsets += check_path(sub, ctx)
            files = sorted(path.glob("*.y*ml"))
            if not files and subsets:
                return subsets
            docs = [d for f in files for d in rd.load_yaml_file(f)]
        else:
            docs = rd.load_yaml_file(path)
    except rd.RenderError as e:
        code = "yaml" if "not valid YAML" in str(e) or "must be a mapping" in str(e) else "kustomize"
        return subsets + [Problem(str(path), "render", code, str(e))]
    except OSError as e:
        return subsets + [Problem(str(path), "render", "yaml", f"cannot read: {e}")]
    if not docs:
        return subsets + [Problem(str(path), "render", "structure", "no manifests found")]
    unmatched = [Problem(str(path), "render", "kustomize", m) for m in rd.unmatched_patch_targets(path, docs)]
    return subsets + unmatched + check_docs(docs, ctx)


def dockerfile_args(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    return dict(re.findall(r"^ARG\s+([A-Z_]+)=(\S+)", path.read_text(), flags=re.M))


def check_dockerfile(path: Path, ctx: Context) -> list[Problem]:
    src = str(path)
    if not path.is_file():
        return [Problem(src, "Dockerfile", "dockerfile", "missing")]
    text, args = path.read_text(), dockerfile_args(path)
    out = []

    def bad(msg: str) -> None:
        out.append(Problem(src, "Dockerfile", "dockerfile", msg))

    if "nvidia/cuda:" not in args.get("CUDA_BASE", "") and not re.search(r"^FROM\s+nvidia/cuda:", text, re.M):
        bad("the base image must be an nvidia/cuda image")
    if args.get("RAY_VERSION") != ctx.ray_version:
        bad(f"ARG RAY_VERSION={args.get('RAY_VERSION')} != {ctx.ray_version}")
    if "ray[default,train,data]==${RAY_VERSION}" not in text:
        bad("ray must be installed pinned to ${RAY_VERSION}")
    tag = args.get("IMAGE_TAG", "")
    if f"ray{ctx.ray_version}" not in tag:
        bad(f"IMAGE_TAG {tag!r} must name the Ray version (ray{ctx.ray_version})")
    version = re.search(r'^version\s*=\s*"([^"]+)"', (ctx.repo_root / "pyproject.toml").read_text(), re.M)
    if version and not tag.startswith(version.group(1) + "-"):
        bad(f"IMAGE_TAG {tag!r} must start with the project version {version.group(1)}-")
    users = re.findall(r"^USER\s+(\S+)", text, re.M)
    if not users or users[-1] in ("root", "0", "0:0"):
        bad("the image must end with a non-root USER")
    if "nvidia_icd.json" not in text or "graphics" not in text:
        bad("the NVIDIA Vulkan ICD JSON and NVIDIA_DRIVER_CAPABILITIES=...graphics are needed for SAPIEN")
    return out


def default_paths(repo_root: Path = REPO_ROOT) -> list[Path]:
    k8s = repo_root / "infra/k8s"
    return [k8s / "base"] + sorted(p for p in (k8s / "overlays").glob("*") if p.is_dir())


def check_tree(repo_root: Path = REPO_ROOT, pending: Iterable[str] = JOB_MODULES,
               ctx: Context | None = None) -> list[Problem]:
    """Everything the CLI checks by default: the Dockerfile, base and every overlay (and ``crd_problem``)."""
    ctx = ctx or default_context(repo_root, pending)
    problems = [p for p in [crd_problem(ctx)] if p] + check_dockerfile(repo_root / "infra/docker/Dockerfile", ctx)
    for p in default_paths(repo_root):
        problems += check_path(p, ctx)
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m infra.check_manifests", description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", type=Path, help="default: Dockerfile, infra/k8s/base, infra/k8s/overlays/*")
    ap.add_argument("--pending", default=",".join(JOB_MODULES),
                    help="job modules that may not exist yet (warning instead of error); '' for none")
    crds = ap.add_mutually_exclusive_group()
    crds.add_argument("--crds", type=Path, metavar="DIR",
                      help=f"folder with the KubeRay v{sc.KUBERAY_VERSION} CRD files (default: ${sc.CRDS_ENV}, "
                           "else infra/schemas/ and shared/schemas/: infra/schemas/README.md)")
    crds.add_argument("--no-crd-schemas", action="store_true",
                      help="check without the KubeRay CRD schemas even where they are found (RayCluster / RayJob "
                           "structure NOT validated: a warning instead of an error)")
    args = ap.parse_args(argv)
    pending = [p for p in args.pending.split(",") if p]
    ctx = default_context(REPO_ROOT, pending, crds=args.crds, crd_schemas=not args.no_crd_schemas)
    try:
        if args.paths:
            problems = [p for p in [crd_problem(ctx)] if p] + [p for path in args.paths for p in check_path(path, ctx)]
        else:
            problems = check_tree(REPO_ROOT, pending, ctx)
    except rd.ToolMissing as e:
        print(f"FAILED: {e}", file=sys.stderr)
        return 1
    for p in problems:
        print(p, file=sys.stderr if p.severity == "error" else sys.stdout)
    errors = [p for p in problems if p.severity == "error"]
    n = len(args.paths) or len(default_paths()) + 1
    print(f"{'FAILED' if errors else 'OK'}: {len(errors)} error(s), {len(problems) - len(errors)} warning(s) "
          f"in {n} checked path(s)")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
