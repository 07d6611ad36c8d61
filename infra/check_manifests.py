"""Check the KubeRay manifests (base + every overlay) and the image definition; exit 1 on any problem.

    python infra/check_manifests.py                      # infra/k8s/base, infra/k8s/overlays/*, the Dockerfile
    python infra/check_manifests.py PATH [PATH ...]      # a kustomization dir, a dir of YAML files, or a file

Each path is rendered (overlays by ``kustomize_lite``) and every object checked:
  * YAML parses (safe_load_all), objects have apiVersion / kind / metadata.name;
  * one Ray version (``RAY_VERSION``) and one image tag (the Dockerfile's IMAGE_TAG) everywhere; token auth on;
  * every container has cpu + memory requests and limits, requests <= limits, GPU requests == limits;
  * rayStartParams are strings and agree with the container (num-cpus <= cpu limit, num-gpus == GPU limit,
    memory <= memory limit, ``resources`` is a JSON map); the cpu / gpu worker groups have their role
    (GPUs only on gpu groups, the custom pool resource, the Vulkan ICD of the node type);
  * volume mounts name declared volumes, claims name a ReadWriteMany PersistentVolumeClaim of the set;
  * RayJobs: ``python -m jobs.NAME ARGS`` names a module in jobs/ whose ``build_parser()`` accepts ARGS,
    absolute paths in ARGS sit on a volume every Ray pod mounts, shutdownAfterJobFinishes /
    activeDeadlineSeconds / backoffLimit / ttlSecondsAfterFinished are set, runtimeEnvYAML equals
    jobs/runtime_env.cluster.yaml, entrypoint resources fit one node and the annotated worker bundles
    (``mobilewam.dev/workers`` x ``mobilewam.dev/worker-resources``) fit the groups' maximum size.
A job module listed in ``--pending`` that does not exist yet, or has no ``build_parser()`` yet, is a warning
(its arguments are then not checked), not an error.
"""
from __future__ import annotations

import argparse
import contextlib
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

try:  # imported as infra.check_manifests
    from infra import kustomize_lite as kz
except ImportError:  # run as a script: infra/ is sys.path[0]
    import kustomize_lite as kz  # type: ignore[no-redef]

REPO_ROOT = Path(__file__).resolve().parents[1]
RAY_VERSION = "2.61.0"
POOL_RESOURCES = {"cpu": "mobilewam_cpu", "gpu": "mobilewam_gpu"}  # = jobs.common.POOL_RESOURCES
VULKAN_ICD = {"cpu": "lvp_icd", "gpu": "nvidia_icd"}
GPU_KEY = "nvidia.com/gpu"
JOB_MODULES = ("gen_sim", "convert_bags", "train", "evaluate", "eval_sweep")  # one RayJob each
ANN_WORKERS, ANN_RESOURCES = "mobilewam.dev/workers", "mobilewam.dev/worker-resources"


@dataclass(frozen=True)
class Problem:
    source: str  # file(s) the object came from
    where: str  # object and field
    code: str  # stable id (tests match on it)
    message: str
    severity: str = "error"  # error | warning

    def __str__(self) -> str:
        src = self.source.replace(str(REPO_ROOT) + "/", "")
        return f"{self.severity.upper()} [{self.code}] {self.where}: {self.message}\n    in {src}"


@dataclass
class Context:
    repo_root: Path = REPO_ROOT
    ray_version: str = RAY_VERSION
    image_tag: str | None = None  # from the Dockerfile
    runtime_env: dict | None = None  # jobs/runtime_env.cluster.yaml
    pending: frozenset[str] = frozenset()


def default_context(repo_root: Path = REPO_ROOT, pending: Iterable[str] = ()) -> Context:
    ctx = Context(repo_root=repo_root, pending=frozenset(pending))
    args = dockerfile_args(repo_root / "infra/docker/Dockerfile")
    ctx.image_tag = args.get("IMAGE_TAG")
    env_file = repo_root / "jobs/runtime_env.cluster.yaml"
    if env_file.is_file():
        ctx.runtime_env = yaml.safe_load(env_file.read_text())
    return ctx


# ------------------------------------------------------------------------------------------ quantities
_MEM = {"": 1, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12, "P": 1e15, "E": 1e18,
        "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "Pi": 2**50, "Ei": 2**60, "m": 1e-3}


def quantity(value: Any) -> float:
    """A Kubernetes quantity ("500m", "16", 4, "64Gi", "1e3") as a float; ValueError if malformed."""
    m = re.fullmatch(r"([0-9.]+(?:[eE][-+]?[0-9]+)?)(m|k|M|G|T|P|E|Ki|Mi|Gi|Ti|Pi|Ei)?", str(value).strip())
    if not m:
        raise ValueError(f"not a Kubernetes quantity: {value!r}")
    return float(m.group(1)) * _MEM[m.group(2) or ""]


def ray_resources_param(value: str) -> dict[str, float]:
    """rayStartParams ``resources``: a JSON map, usually quoted once more ('"{\\"a\\": 1}"')."""
    s = value.strip()
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "\"'":
        s = s[1:-1].replace('\\"', '"')
    d = json.loads(s)
    if not isinstance(d, dict) or not all(isinstance(v, (int, float)) for v in d.values()):
        raise ValueError("must be a JSON map of resource name -> number")
    return {str(k): float(v) for k, v in d.items()}


# ------------------------------------------------------------------------------------------ checker
@dataclass
class _Checker:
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
        where = f"{where} container {c.get('name', '?')}"
        image = c.get("image")
        if not isinstance(image, str) or not image:
            self.add(where, "image", "no image")
        else:
            self.images.setdefault(image, where)
            tag = image.rpartition(":")[2] if ":" in image.rpartition("/")[2] else ""
            if self.ctx.image_tag and tag != self.ctx.image_tag:
                self.add(where, "image-tag", f"image {image!r} does not use the project tag "
                                             f"{self.ctx.image_tag!r} (infra/docker/Dockerfile IMAGE_TAG)")
        res = c.get("resources") or {}
        out: dict[str, dict[str, float]] = {"requests": {}, "limits": {}}
        for kind in ("requests", "limits"):
            for key, value in (res.get(kind) or {}).items():
                try:
                    out[kind][key] = quantity(value)
                except ValueError as e:
                    self.add(where, "resources", f"{kind}.{key}: {e}")
            for key in ("cpu", "memory"):
                if key not in out[kind]:
                    self.add(where, "resources-missing", f"no explicit {kind}.{key}")
        for key, req in out["requests"].items():
            lim = out["limits"].get(key)
            if lim is not None and req > lim + 1e-9:
                self.add(where, "requests-exceed-limits",
                         f"requests.{key} {res['requests'][key]} > limits.{key} {res['limits'][key]}")
        if out["requests"].get(GPU_KEY, out["limits"].get(GPU_KEY)) != out["limits"].get(GPU_KEY):
            self.add(where, "gpu-request-limit", f"{GPU_KEY} requests must equal limits (Kubernetes rule)")
        return out

    def pod(self, template: dict, where: str) -> tuple[dict, dict[str, dict[str, float]], list[str]]:
        """Checks a pod template; returns (ray container, its resources, shared mount paths)."""
        spec = (template or {}).get("spec") or {}
        containers = spec.get("containers") or []
        if not containers:
            self.add(where, "structure", "pod template has no containers")
            return {}, {"requests": {}, "limits": {}}, []
        sc = spec.get("securityContext") or {}
        if not sc.get("runAsNonRoot") or sc.get("runAsUser") == 0:
            self.add(where, "non-root", "pod securityContext must set runAsNonRoot: true (and not runAsUser 0)")
        volumes = {v.get("name"): v for v in spec.get("volumes") or []}
        for v in volumes.values():
            claim = (v.get("persistentVolumeClaim") or {}).get("claimName")
            if claim is not None and claim not in self.claims:
                self.add(where, "volume", f"volume {v.get('name')!r} claims {claim!r}, which is not a "
                                          f"ReadWriteMany PersistentVolumeClaim of this set {sorted(self.claims)}")
        shared: list[str] = []
        resources = {"requests": {}, "limits": {}}
        for i, c in enumerate(containers):
            r = self.container(c, where)
            if i == 0:
                resources = r
            for m in c.get("volumeMounts") or []:
                vol = volumes.get(m.get("name"))
                if vol is None:
                    self.add(f"{where} container {c.get('name')}", "volume",
                             f"volumeMount {m.get('name')!r} names no volume of the pod")
                elif i == 0 and "persistentVolumeClaim" in vol:
                    shared.append(str(m.get("mountPath", "")).rstrip("/"))
        return containers[0], resources, shared

    # -- clusters ---------------------------------------------------------------------------------
    def cluster(self, spec: dict, where: str) -> dict | None:
        """Checks a RayCluster spec; returns {"groups": [...], "head": node, "shared": mounts} or None."""
        if not isinstance(spec, dict):
            self.add(where, "structure", "no cluster spec")
            return None
        if str(spec.get("rayVersion")) != self.ctx.ray_version:
            self.add(where, "ray-version", f"rayVersion {spec.get('rayVersion')!r} != {self.ctx.ray_version!r}")
        if (spec.get("authOptions") or {}).get("mode") != "token":
            self.add(where, "auth", "set authOptions.mode: token (Ray 2.61 requires a token on every node; "
                                    "KubeRay then creates and injects it)")
        auto = (spec.get("autoscalerOptions") or {}).get("resources")
        if spec.get("enableInTreeAutoscaling") and auto is not None:
            self._autoscaler(auto, where)
        head = spec.get("headGroupSpec")
        if not isinstance(head, dict):
            self.add(where, "structure", "no headGroupSpec")
            return None
        info: dict[str, Any] = {"groups": [], "shared": []}
        info["head"], mounts = self.group(head, f"{where} head", role=None)
        shared_sets = [set(mounts)]
        names = set()
        for g in spec.get("workerGroupSpecs") or []:
            name = str(g.get("groupName", "?"))
            gw = f"{where} workerGroup {name}"
            if name in names:
                self.add(gw, "structure", "duplicate groupName")
            names.add(name)
            role = "gpu" if "gpu" in name else "cpu" if "cpu" in name else None
            node, mounts = self.group(g, gw, role)
            shared_sets.append(set(mounts))
            try:
                lo, n, hi = (int(g.get(k, d)) for k, d in (("minReplicas", 0), ("replicas", 0),
                                                           ("maxReplicas", 2**31 - 1)))
                if not lo <= n <= hi:
                    self.add(gw, "replicas", f"need minReplicas {lo} <= replicas {n} <= maxReplicas {hi}")
            except (TypeError, ValueError):
                self.add(gw, "replicas", "minReplicas / replicas / maxReplicas must be integers")
                hi = 0
            info["groups"].append({"name": name, "node": node, "max": hi})
        info["shared"] = sorted(set.intersection(*shared_sets)) if shared_sets else []
        return info

    def _autoscaler(self, res: dict, where: str) -> None:
        for key, req in (res.get("requests") or {}).items():
            lim = (res.get("limits") or {}).get(key)
            try:
                if lim is not None and quantity(req) > quantity(lim):
                    self.add(f"{where} autoscaler", "requests-exceed-limits", f"requests.{key} {req} > limits {lim}")
            except ValueError as e:
                self.add(f"{where} autoscaler", "resources", str(e))

    def group(self, g: dict, where: str, role: str | None) -> tuple[dict[str, float], list[str]]:
        """Checks one head/worker group; returns (its Ray node resources, shared mount paths)."""
        c, res, shared = self.pod(g.get("template"), where)
        lim = {**res["requests"], **res["limits"]}
        params = g.get("rayStartParams") or {}
        for k, v in params.items():
            if not isinstance(v, str):
                self.add(where, "ray-start-params", f"rayStartParams.{k} must be a string (KubeRay), got {v!r}")
        node = {"CPU": lim.get("cpu", 0.0), "GPU": lim.get(GPU_KEY, 0.0)}
        checks = (("num-cpus", "CPU", "cpu", "<="), ("num-gpus", "GPU", GPU_KEY, "=="), ("memory", None, "memory", "<="))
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
        if "resources" in params and isinstance(params["resources"], str):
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
                                                 "in rayStartParams.resources (jobs.common.pool_resources)")
        icd = {e.get("name"): str(e.get("value", "")) for e in c.get("env") or []}.get("VK_ICD_FILENAMES", "")
        if VULKAN_ICD[role] not in icd:
            self.add(where, "vulkan-icd", f"set env VK_ICD_FILENAMES to the {VULKAN_ICD[role]} JSON so SAPIEN "
                                          f"finds a Vulkan device (got {icd!r})")

    # -- RayJobs ----------------------------------------------------------------------------------
    def rayjob(self, doc: dict, where: str) -> None:
        spec = doc.get("spec") or {}
        for key, lo in (("activeDeadlineSeconds", 1), ("backoffLimit", 0), ("ttlSecondsAfterFinished", 0)):
            v = spec.get(key)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                self.add(where, "rayjob-lifecycle", f"spec.{key} must be an integer >= {lo}, got {v!r}")
        if spec.get("shutdownAfterJobFinishes") is not True:
            self.add(where, "rayjob-lifecycle", "spec.shutdownAfterJobFinishes must be true")
        if "rayClusterSpec" not in spec:
            self.add(where, "structure", "RayJobs here create their own cluster: spec.rayClusterSpec is missing")
            return
        info = self.cluster(spec["rayClusterSpec"], f"{where} rayClusterSpec")
        tmpl = spec.get("submitterPodTemplate")
        submitter_mounts: list[str] = []
        if tmpl is not None:
            _, _, submitter_mounts = self.pod(tmpl, f"{where} submitter")
        self._runtime_env(spec, where)
        argv = self._entrypoint(str(spec.get("entrypoint", "")), where)
        if info is None:
            return
        if argv is not None:
            self._storage_paths(argv, info["shared"], where)
            for tok in argv:  # the submitter's shell expands globs: it must see the files
                if any(ch in tok for ch in "*?[") and tok.startswith("/") and \
                        not any(tok.startswith(m + "/") for m in submitter_mounts if m):
                    self.add(where, "storage-path", f"glob {tok!r} expands in the submitter pod, which does not "
                                                    f"mount it (mounts: {submitter_mounts})")
        self._entrypoint_fit(spec, info, where)
        self._capacity(doc, info, where)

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
        if not (self.ctx.repo_root / "jobs" / f"{name}.py").is_file():
            if name in self.ctx.pending:
                self.add(where, "entrypoint-pending", f"jobs/{name}.py does not exist yet (pending)", "warning")
            else:
                self.add(where, "entrypoint-missing", f"jobs/{name}.py does not exist")
            return args
        parser = _job_parser(self.ctx.repo_root, name)
        if isinstance(parser, str):
            if name in self.ctx.pending and "no build_parser" in parser:
                self.add(where, "entrypoint-pending", f"{parser}: its arguments are not checked yet", "warning")
            else:
                self.add(where, "entrypoint-parser", parser)
            return args
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                parser.parse_args(args)
        except SystemExit:
            msg = err.getvalue().strip().splitlines()
            self.add(where, "entrypoint-args", f"jobs.{name} rejects {shlex.join(args)!r}: "
                                               f"{msg[-1] if msg else 'argparse error'}")
        return args

    def _storage_paths(self, argv: list[str], shared: list[str], where: str) -> None:
        for tok in argv:
            value = tok.split("=", 1)[1] if tok.startswith("--") and "=" in tok else tok
            if value.startswith("/") and not any(value == m or value.startswith(m + "/") for m in shared if m):
                self.add(where, "storage-path", f"path {value!r} is not on a volume every Ray pod mounts "
                                                f"(shared mounts: {shared}); use the shared volume or a URL")

    def _entrypoint_fit(self, spec: dict, info: dict, where: str) -> None:
        try:
            need = {"CPU": float(spec.get("entrypointNumCpus") or 0), "GPU": float(spec.get("entrypointNumGpus") or 0)}
        except (TypeError, ValueError) as e:
            self.add(where, "entrypoint-resources", f"entrypointNumCpus / entrypointNumGpus must be numbers: {e}")
            return
        if spec.get("entrypointResources"):
            try:
                need.update(ray_resources_param(str(spec["entrypointResources"])))
            except ValueError as e:
                self.add(where, "entrypoint-resources", f"entrypointResources: {e}")
                return
        nodes = [info["head"]] + [g["node"] for g in info["groups"] if g["max"] > 0]
        if not any(_fits(need, n) for n in nodes):
            self.add(where, "entrypoint-resources", f"entrypoint needs {_fmt(need)}, which fits no node type")

    def _capacity(self, doc: dict, info: dict, where: str) -> None:
        ann = (doc.get("metadata") or {}).get("annotations") or {}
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


_PARSERS: dict[tuple[str, str], Any] = {}


def _job_parser(repo_root: Path, name: str) -> Any:
    """The job's ``build_parser()`` result, or a message saying why there is none."""
    key = (str(repo_root), name)
    if key not in _PARSERS:
        if str(repo_root) not in sys.path:
            sys.path.insert(0, str(repo_root))
        try:
            module = importlib.import_module(f"jobs.{name}")
        except Exception as e:  # report any import failure as a manifest problem, with its cause
            _PARSERS[key] = f"importing jobs.{name} failed: {type(e).__name__}: {e}"
        else:
            build = getattr(module, "build_parser", None)
            _PARSERS[key] = build() if callable(build) else \
                f"jobs.{name} exposes no build_parser() (needed to check the manifest's arguments)"
    return _PARSERS[key]


# ------------------------------------------------------------------------------------------ entry points
def check_docs(docs: list[kz.Doc], ctx: Context) -> list[Problem]:
    """Check one rendered set of objects (a kustomization's output, or the files of one directory)."""
    ck = _Checker(ctx)
    for d in docs:
        if d.kind == "PersistentVolumeClaim" and "ReadWriteMany" in ((d.data.get("spec") or {}).get("accessModes") or []):
            ck.claims.add(d.name)
    for d in docs:
        ck.source = d.source
        where = d.ident
        meta = d.data.get("metadata")
        if not d.data.get("apiVersion") or not d.data.get("kind") or not isinstance(meta, dict) or not meta.get("name"):
            ck.add(where, "structure", "needs apiVersion, kind and metadata.name")
            continue
        if d.kind == "RayCluster":
            ck.cluster(d.data.get("spec"), where)
        elif d.kind == "RayJob":
            ck.rayjob(d.data, where)
        elif d.kind == "PersistentVolumeClaim" and d.name not in ck.claims:
            ck.add(where, "volume", "the shared claim must be ReadWriteMany (every pod mounts it)")
    if len(ck.images) > 1:
        ck.source = "(whole set)"
        ck.add("images", "image-tag", f"more than one image in one set: {sorted(ck.images)}")
    return ck.problems


def check_path(path: Path, ctx: Context) -> list[Problem]:
    """Render ``path`` and check it: a kustomization dir is one set; another dir is the set of its YAML
    files, and each of its subdirectories is checked on its own (recursively); a file is one set."""
    path = Path(path)
    subsets: list[Problem] = []
    try:
        if path.is_dir() and kz.find_kustomization(path):
            docs = kz.render(path)
        elif path.is_dir():
            for sub in sorted(p for p in path.iterdir() if p.is_dir()):
                subsets += check_path(sub, ctx)
            files = sorted(path.glob("*.y*ml"))
            if not files and subsets:
                return subsets
            docs = [d for f in files for d in kz.load_yaml_file(f)]
        else:
            docs = kz.load_yaml_file(path)
    except kz.KustomizeError as e:
        return subsets + [Problem(str(path), "render", "yaml", str(e))]
    except OSError as e:
        return subsets + [Problem(str(path), "render", "yaml", f"cannot read: {e}")]
    if not docs:
        return subsets + [Problem(str(path), "render", "structure", "no manifests found")]
    return subsets + check_docs(docs, ctx)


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


def check_tree(repo_root: Path = REPO_ROOT, pending: Iterable[str] = JOB_MODULES) -> list[Problem]:
    """Everything the CLI checks by default: the Dockerfile, base and every overlay; plus one image tag
    across all of them (overlays may rename the registry, never the tag)."""
    ctx = default_context(repo_root, pending)
    problems = check_dockerfile(repo_root / "infra/docker/Dockerfile", ctx)
    for p in default_paths(repo_root):
        problems += check_path(p, ctx)
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python infra/check_manifests.py", description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", type=Path, help="default: Dockerfile, infra/k8s/base, infra/k8s/overlays/*")
    ap.add_argument("--pending", default=",".join(JOB_MODULES),
                    help="job modules that may not exist yet (warning instead of error); '' for none")
    args = ap.parse_args(argv)
    pending = [p for p in args.pending.split(",") if p]
    if args.paths:
        ctx = default_context(REPO_ROOT, pending)
        problems = [p for path in args.paths for p in check_path(path, ctx)]
    else:
        problems = check_tree(REPO_ROOT, pending)
    for p in problems:
        print(p, file=sys.stderr if p.severity == "error" else sys.stdout)
    errors = [p for p in problems if p.severity == "error"]
    n = len(args.paths) or len(default_paths()) + 1
    print(f"{'FAILED' if errors else 'OK'}: {len(errors)} error(s), {len(problems) - len(errors)} warning(s) "
          f"in {n} checked path(s)")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
