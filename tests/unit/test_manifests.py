"""infra/check_manifests.py on the real manifests (must pass) and on the broken fixtures (must be rejected)."""
from __future__ import annotations

import copy
import importlib
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from infra import check_manifests as cm  # noqa: E402
from infra import kustomize_lite as kz  # noqa: E402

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
        m = re.search(r"jobs/(\w+)\.py does not exist|jobs\.(\w+) exposes no build_parser", p.message)
        module = m.group(1) or m.group(2)
        assert module in cm.JOB_MODULES
        if m.group(1):
            assert not (REPO / "jobs" / f"{module}.py").exists()
        else:
            assert not hasattr(importlib.import_module(f"jobs.{module}"), "build_parser")


def test_real_manifests_cover_every_job_and_one_image():
    docs = [d for path in RENDERED for d in kz.render(path)]
    images = {c["image"].rsplit(":", 1)[1] for d in docs for c in _containers(d.data)}
    assert images == {cm.default_context(REPO).image_tag}
    for path in RENDERED:
        jobs = {d.data["spec"]["entrypoint"].split()[2] for d in kz.render(path) if d.kind == "RayJob"}
        assert jobs == {f"jobs.{m}" for m in cm.JOB_MODULES}, (path, jobs)
        versions = {d.data["spec"].get("rayVersion") or d.data["spec"]["rayClusterSpec"]["rayVersion"]
                    for d in kz.render(path) if d.kind in ("RayCluster", "RayJob")}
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
        train = next(d for d in kz.render(path) if d.name == "mobilewam-train")
        g = train.data["spec"]["rayClusterSpec"]["workerGroupSpecs"][1]
        return g["maxReplicas"], g["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"]

    assert gpu_group(REPO / "infra/k8s/base") == (2, "1")
    assert gpu_group(REPO / "infra/k8s/overlays/dev") == (1, "1")
    assert gpu_group(REPO / "infra/k8s/overlays/prod") == (4, "8")
    prod = kz.render(REPO / "infra/k8s/overlays/prod")
    assert {d.data["metadata"]["namespace"] for d in prod} == {"mobilewam"}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_broken_fixture_is_rejected(case: Path):
    problems = cm.check_path(case, cm.default_context(REPO, cm.JOB_MODULES))
    codes = {p.code for p in _errors(problems)}
    assert codes == _expected(case), "\n".join(map(str, problems))


def test_cli_exit_codes():
    ok = subprocess.run([sys.executable, "infra/check_manifests.py"], cwd=REPO, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([sys.executable, "infra/check_manifests.py", str(BROKEN)], cwd=REPO,
                         capture_output=True, text=True)
    assert bad.returncode == 1
    for case in CASES:
        assert f"broken_manifests/{case.name}/" in bad.stderr, f"no problem reported for {case.name}"
    assert "FAILED" in bad.stdout


@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl (kustomize) is not installed: "
                    "cross-check of kustomize_lite against the real kustomize not possible here")
@pytest.mark.parametrize("path", RENDERED + [c for c in CASES if kz.find_kustomization(c)],
                         ids=lambda p: p.name)
def test_kustomize_lite_matches_kubectl(path: Path):
    ref = subprocess.run(["kubectl", "kustomize", str(path)], capture_output=True, text=True, check=True).stdout
    theirs = {f"{d['kind']}/{d['metadata']['name']}": d for d in yaml.safe_load_all(ref) if d}
    mine = {d.ident: d.data for d in kz.render(path)}
    assert mine == theirs


def test_json_patch_and_merge_patch():
    doc = {"a": {"b": [1, 2]}, "c": 1}
    assert kz.json_patch(doc, [{"op": "add", "path": "/a/b/-", "value": 3},
                               {"op": "replace", "path": "/c", "value": 2},
                               {"op": "remove", "path": "/a/b/0"}]) == {"a": {"b": [2, 3]}, "c": 2}
    assert doc == {"a": {"b": [1, 2]}, "c": 1}  # the input is not modified
    with pytest.raises(kz.KustomizeError, match="no key 'x'"):
        kz.json_patch(doc, [{"op": "replace", "path": "/x/y", "value": 1}])
    with pytest.raises(kz.KustomizeError, match="not supported"):
        kz.json_patch(doc, [{"op": "move", "from": "/c", "path": "/d"}])
    assert kz.merge_patch(doc, {"a": {"d": 1}, "c": None}) == {"a": {"b": [1, 2], "d": 1}}


def test_unsupported_kustomization_and_bad_patch_name_the_file(tmp_path: Path):
    (tmp_path / "kustomization.yaml").write_text("resources: [../x]\nreplicas: [{name: a, count: 2}]\n")
    with pytest.raises(kz.KustomizeError, match=r"kustomization.yaml: unsupported kustomization field.*replicas"):
        kz.render(tmp_path)
    base = tmp_path / "k"
    base.mkdir()
    (base / "kustomization.yaml").write_text(
        f"resources: [{REPO / 'infra/k8s/base'}]\npatches:\n  - target: {{kind: RayJob, name: nope}}\n"
        "    patch: '[]'\n")
    with pytest.raises(kz.KustomizeError, match="matches no resource"):
        kz.render(base)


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
    docs = kz.render(REPO / "infra/k8s/base")
    job = next(d for d in docs if d.name == "mobilewam-train")
    bad = copy.deepcopy(job.data)
    bad["spec"]["rayClusterSpec"]["workerGroupSpecs"][1]["rayStartParams"]["num-gpus"] = "2"
    problems = cm.check_docs([d for d in docs if d.kind == "PersistentVolumeClaim"] + [kz.Doc(bad, "mem")],
                             cm.default_context(REPO, cm.JOB_MODULES))
    assert [p.code for p in _errors(problems)] == ["ray-start-params"]
    assert "num-gpus 2 must be == the container's nvidia.com/gpu limit 1" in _errors(problems)[0].message
