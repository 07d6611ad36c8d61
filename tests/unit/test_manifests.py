"""infra/check_manifests.py on the real manifests (must pass) and on the broken fixtures (must be rejected).

Rendering is the real kustomize (``kubectl kustomize``) and structure is checked by the KubeRay CRD / core
Kubernetes schemas, so neither is skipped here: without kubectl or the schemas these tests fail, naming what is
missing. No fixture changed its code from the hand-written checker this one replaced (kustomize_lite +
structural checks): where a fixture's problem is now a schema error (``ray-start-params``: num-gpus given as an
integer), ``SCHEMA_CODES`` maps the error to the rule's code. Two fixtures are new: ``unknown-field`` (code
``schema``: a misspelt field, which the old checker passed) and ``patch-target`` (code ``kustomize``: a patch
whose target selects nothing, which kustomize_lite refused and the real kustomize applies to nothing silently).
"""
from __future__ import annotations

import copy
import importlib
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from infra import check_manifests as cm  # noqa: E402
from infra import render as rd  # noqa: E402
from infra import schemas as sc  # noqa: E402

BROKEN = REPO / "tests/fixtures/broken_manifests"
CASES = sorted(p for p in BROKEN.iterdir() if p.is_dir())
RENDERED = [REPO / "infra/k8s/base", *sorted((REPO / "infra/k8s/overlays").iterdir())]


def _expected(case: Path) -> set[str]:
    for f in sorted(case.iterdir()):
        m = re.search(r"^# expect: (.+)$", f.read_text(), re.M)
        if m:
            return {c.strip() for c in m.group(1).split(",")}
    raise AssertionError(f"{case}: no '# expect: code, ...' line")


def _errors(problems):
    return [p for p in problems if p.severity == "error"]


def test_real_manifests_pass():
    problems = cm.check_tree(REPO)
    assert not _errors(problems), "\n".join(map(str, _errors(problems)))
    for p in problems:  # the only warnings allowed: job modules not written yet / without build_parser()
        assert p.code == "entrypoint-pending", str(p)
        m = re.search(r"jobs\.(\w+) does not exist|jobs\.(\w+) exposes no build_parser", p.message)
        module = m.group(1) or m.group(2)
        assert module in cm.JOB_MODULES
        if m.group(1):
            assert importlib.util.find_spec(f"jobs.{module}") is None
        else:
            assert not hasattr(importlib.import_module(f"jobs.{module}"), "build_parser")


def test_real_manifests_cover_every_job_and_one_image():
    docs = [d for path in RENDERED for d in rd.render(path)]
    images = {c["image"].rsplit(":", 1)[1] for d in docs for c in _containers(d.data)}
    assert images == {cm.default_context(REPO).image_tag}
    for path in RENDERED:
        jobs = {d.data["spec"]["entrypoint"].split()[2] for d in rd.render(path) if d.kind == "RayJob"}
        assert jobs == {f"jobs.{m}" for m in cm.JOB_MODULES}, (path, jobs)
        versions = {d.data["spec"].get("rayVersion") or d.data["spec"]["rayClusterSpec"]["rayVersion"]
                    for d in rd.render(path) if d.kind in ("RayCluster", "RayJob")}
        assert versions == {cm.RAY_VERSION}


def _containers(node):
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "containers":
                yield from v
            else:
                yield from _containers(v)
    elif isinstance(node, list):
        for v in node:
            yield from _containers(v)


def test_overlays_resize_the_groups():
    def gpu_group(path):
        train = next(d for d in rd.render(path) if d.name == "mobilewam-train")
        g = train.data["spec"]["rayClusterSpec"]["workerGroupSpecs"][1]
        return g["maxReplicas"], g["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"]

    assert gpu_group(REPO / "infra/k8s/base") == (2, "1")
    assert gpu_group(REPO / "infra/k8s/overlays/dev") == (1, "1")
    assert gpu_group(REPO / "infra/k8s/overlays/prod") == (4, "8")
    prod = rd.render(REPO / "infra/k8s/overlays/prod")
    assert {d.data["metadata"]["namespace"] for d in prod} == {"mobilewam"}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_broken_fixture_is_rejected(case: Path):
    problems = cm.check_path(case, cm.default_context(REPO, cm.JOB_MODULES))
    codes = {p.code for p in _errors(problems)}
    assert codes == _expected(case), "\n".join(map(str, problems))


def test_cli_exit_codes():
    for cli in (["infra/check_manifests.py"], ["-m", "infra.check_manifests"]):
        ok = subprocess.run([sys.executable, *cli], cwd=REPO, capture_output=True, text=True)
        assert ok.returncode == 0 and ok.stdout.startswith("OK: 0 error(s)"), ok.stderr
    bad = subprocess.run([sys.executable, "infra/check_manifests.py", str(BROKEN)], cwd=REPO,
                         capture_output=True, text=True)
    assert bad.returncode == 1
    for case in CASES:
        assert f"broken_manifests/{case.name}/" in bad.stderr, f"no problem reported for {case.name}"
    assert "FAILED" in bad.stdout


def test_quantities_and_ray_resources():
    assert cm.quantity("500m") == 0.5 and cm.quantity(4) == 4 and cm.quantity("64Gi") == 64 * 2**30
    assert cm.quantity("1e3") == 1000 and cm.quantity("2G") == 2e9
    with pytest.raises(ValueError):
        cm.quantity("lots")
    assert cm.ray_resources_param('"{\\"mobilewam_cpu\\": 16}"') == {"mobilewam_cpu": 16.0}
    assert cm.ray_resources_param('{"a": 1}') == {"a": 1.0}
    with pytest.raises(ValueError):
        cm.ray_resources_param('"{\\"a\\": \\"x\\"}"')


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("ARG RAY_VERSION=2.61.0", "ARG RAY_VERSION=2.9.0"), "RAY_VERSION"),
    (lambda s: s.replace("USER ray", "USER root"), "non-root USER"),
    (lambda s: s.replace("nvidia/cuda:", "ubuntu:"), "nvidia/cuda"),
    (lambda s: s.replace("nvidia_icd.json", "icd.json"), "Vulkan ICD"),
    (lambda s: s.replace("ARG IMAGE_TAG=0.1.0-", "ARG IMAGE_TAG=9.9.9-"), "project version"),
])
def test_dockerfile_check(tmp_path: Path, edit, message):
    real = (REPO / "infra/docker/Dockerfile").read_text()
    ctx = cm.default_context(REPO)
    assert cm.check_dockerfile(REPO / "infra/docker/Dockerfile", ctx) == []
    broken = tmp_path / "Dockerfile"
    broken.write_text(edit(real))
    problems = cm.check_dockerfile(broken, ctx)
    assert any(message in p.message for p in problems), problems


def test_check_docs_on_plain_objects():
    """check_docs works on in-memory objects too (what a tool generating manifests would call)."""
    docs = rd.render(REPO / "infra/k8s/base")
    job = next(d for d in docs if d.name == "mobilewam-train")
    bad = copy.deepcopy(job.data)
    bad["spec"]["rayClusterSpec"]["workerGroupSpecs"][1]["rayStartParams"]["num-gpus"] = "2"
    problems = cm.check_docs([d for d in docs if d.kind == "PersistentVolumeClaim"] + [rd.Doc(bad, "mem")],
                             cm.default_context(REPO, cm.JOB_MODULES))
    assert [p.code for p in _errors(problems)] == ["ray-start-params"]
    assert "num-gpus 2 must be == the container's nvidia.com/gpu limit 1" in _errors(problems)[0].message


def test_without_kubectl_nothing_is_checked_and_one_line_says_why(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))  # no kubectl on it
    assert cm.main([]) == 1
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("FAILED: kubectl not found on PATH"), (out, err)
    with pytest.raises(rd.ToolMissing, match="kubectl not found"):
        cm.check_path(REPO / "infra/k8s/base", cm.default_context(REPO))


def test_kustomize_failure_names_the_kustomization(tmp_path: Path):
    (tmp_path / "kustomization.yaml").write_text("resources: [missing.yaml]\n")
    problems = cm.check_path(tmp_path, cm.default_context(REPO))
    assert [p.code for p in problems] == ["kustomize"], problems
    assert f"{tmp_path}/kustomization.yaml: kubectl kustomize failed:" in problems[0].message
    assert "missing.yaml" in problems[0].message


def _base_docs():
    return rd.render(REPO / "infra/k8s/base")


@pytest.mark.parametrize("edit, code, message", [
    (lambda c: c["spec"]["workerGroupSpecs"][0].update(minReplica=1), "schema", "'minReplica' was unexpected"),
    (lambda c: c["spec"]["workerGroupSpecs"][0].update(replicas="2"), "replicas", "'2' is not of type 'integer'"),
    (lambda c: c["spec"]["authOptions"].update(mode="tokens"), "auth", "'tokens' is not one of"),
    (lambda c: c["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0]["resources"]["limits"]
     .update(cpu="lots"), "resources", "'lots' does not match"),
    (lambda c: c["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0].pop("name"), "schema",
     "'name' is a required property"),
    (lambda c: c["metadata"].update(annotations={"mobilewam.dev/workers": 2}), "schema", "2 is not of type"),
    (lambda c: c.update(apiVersion="ray.io/v1alpha1"), "schema", "no schema for ray.io/v1alpha1 RayCluster"),
])
def test_crd_schema_errors_get_the_rule_code(edit, code, message):
    """The KubeRay CRD schema (strict, as kubectl apply) rejects what the old structural checks did and more."""
    docs = _base_docs()
    cluster = next(d for d in docs if d.kind == "RayCluster")
    bad = copy.deepcopy(cluster.data)
    edit(bad)
    problems = _errors(cm.check_docs([d for d in docs if d.kind == "PersistentVolumeClaim"] + [rd.Doc(bad, "mem")],
                                     cm.default_context(REPO, cm.JOB_MODULES)))
    assert {p.code for p in problems} == {code}, "\n".join(map(str, problems))
    assert message in problems[0].message, problems[0]


def test_core_kinds_are_validated_by_the_kubernetes_schemas():
    pvc = next(d for d in _base_docs() if d.kind == "PersistentVolumeClaim").data
    typo = copy.deepcopy(pvc)
    typo["spec"]["accessMode"] = typo["spec"].pop("accessModes")
    cfg = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "c"}, "data": {"n": 1}}
    unknown = {"apiVersion": "example.com/v1", "kind": "Widget", "metadata": {"name": "w"}}
    schemas = sc.schemas_for(REPO)
    assert schemas.errors(pvc) == [] and schemas.errors({**cfg, "data": {"n": "1"}}) == []
    assert any("'accessMode' was unexpected" in e.message for e in schemas.errors(typo))
    assert [e.where for e in schemas.errors(cfg)] == ["data.n"]
    assert "no schema for example.com/v1 Widget" in schemas.errors(unknown)[0].message
    assert schemas.errors({"kind": "ConfigMap"})[0].message == "needs apiVersion, kind and metadata.name"


def test_a_schema_error_does_not_hide_the_rules():
    """ray-start-params: num-gpus is an integer (schema) and num-cpus 64 exceeds the pod (rule): both reported."""
    problems = _errors(cm.check_path(BROKEN / "ray-start-params", cm.default_context(REPO, cm.JOB_MODULES)))
    messages = "\n".join(p.message for p in problems)
    assert "1 is not of type 'string'" in messages and "num-cpus 64 must be <= the container's cpu limit 16" in messages


def test_crd_files_must_be_the_kuberay_release(tmp_path: Path):
    with pytest.raises(rd.ToolMissing, match=f"KubeRay v{sc.KUBERAY_VERSION} CRD ray.io_rayclusters.yaml not found"):
        sc.Schemas(tmp_path).validator("ray.io/v1", "RayCluster")
    real = next(d for d in sc.crd_dirs(REPO) if d.is_dir())
    fake = tmp_path / "infra/schemas" / real.name
    fake.mkdir(parents=True)
    (fake / "ray.io_rayclusters.yaml").write_bytes((real / "ray.io_rayclusters.yaml").read_bytes() + b"\n")
    with pytest.raises(rd.ToolMissing, match="sha256 differs"):
        sc.Schemas(tmp_path).validator("ray.io/v1", "RayCluster")


def test_pool_resources_match_the_core():
    from mobilewam.runtime.cluster import POOL_RESOURCES

    assert cm.POOL_RESOURCES == POOL_RESOURCES
