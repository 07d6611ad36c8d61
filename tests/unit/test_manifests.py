"""infra/check_manifests.py on the real manifests (must pass) and on the broken fixtures (must be rejected).

Rendering is the real kustomize (``kubectl kustomize``) and core kinds are checked by the kubernetes-validate
schemas: neither is skipped here (without them these tests fail, naming what is missing). The KubeRay CRD
files are not in the repository (files brought by fetch are never committed; ``infra/schemas/README.md``), so
the tests run in two modes:
  * ``rules`` (always, what CI on a fresh clone runs): ``--no-crd-schemas``: RayCluster / RayJob held to the
    project's rules only. Every fixture without a ``# needs: crd-schemas`` line must be caught by its rule here.
  * ``crds`` (where the CRD files are found): the full check. Tests that only the CRD schemas can pass (the
    ``unknown-field`` fixture, the schema-error -> code mapping, the export / release checks) run only here and
    otherwise skip, saying why and where the files go.
No fixture changed its code from the hand-written checker this one replaced (kustomize_lite + structural checks):
where a fixture's problem is now a schema error (``ray-start-params``: num-gpus given as an integer),
``SCHEMA_CODES`` maps the error to the rule's code. Two fixtures are new: ``unknown-field`` (code ``schema``: a
misspelt field, which the old checker passed) and ``patch-target`` (code ``kustomize``: a patch whose target
selects nothing, which kustomize_lite refused and the real kustomize applies to nothing silently).
"""
from __future__ import annotations

import copy
import importlib
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from infra import check_manifests as cm  # noqa: E402
from infra import render as rd  # noqa: E402
from infra import schemas as sc  # noqa: E402

BROKEN = REPO / "tests/fixtures/broken_manifests"
CASES = sorted(p for p in BROKEN.iterdir() if p.is_dir())
RENDERED = [REPO / "infra/k8s/base", *sorted((REPO / "infra/k8s/overlays").iterdir())]

CRD_DIRS = sc.crd_dirs(REPO)  # $MOBILEWAM_KUBERAY_CRDS, else infra/schemas/ and shared/schemas/
CRD_DIR = sc.find_crds(CRD_DIRS)
NEEDS_CRDS = pytest.mark.skipif(
    CRD_DIR is None,
    reason=f"needs the KubeRay v{sc.KUBERAY_VERSION} CRD schemas, which are not in the repository (the project may "
           f"not commit fetched files) and were not found in {', '.join(map(str, CRD_DIRS))}: put "
           f"{' and '.join(c.file for c in sc.CRDS.values())} in infra/schemas/kuberay-v{sc.KUBERAY_VERSION}/ "
           f"or point ${sc.CRDS_ENV} at them (infra/schemas/README.md)")
DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
MODES = [pytest.param("rules", id="rules"), pytest.param("crds", id="crds", marks=NEEDS_CRDS)]


def _ctx(mode: str, pending=cm.JOB_MODULES) -> cm.Context:
    """``rules``: without the CRD schemas on purpose (--no-crd-schemas); ``crds``: with the files found."""
    if mode == "rules":
        return cm.default_context(REPO, pending, crd_schemas=False)
    assert CRD_DIR is not None
    return cm.default_context(REPO, pending, crds=CRD_DIR)


def _header(case: Path, key: str) -> str | None:
    for f in sorted(case.iterdir()):
        m = re.search(rf"^# {key}: (.+)$", f.read_text(), re.M)
        if m:
            return m.group(1)
    return None


def _expected(case: Path) -> set[str]:
    line = _header(case, "expect")
    assert line, f"{case}: no '# expect: code, ...' line"
    return {c.strip() for c in line.split(",")}


CRD_ONLY = [c for c in CASES if (_header(c, "needs") or "").startswith("crd-schemas")]
FIXTURES = [pytest.param(c, "crds", id=f"{c.name}-crds", marks=NEEDS_CRDS) for c in CASES] + \
    [pytest.param(c, "rules", id=f"{c.name}-rules") for c in CASES if c not in CRD_ONLY]


def _errors(problems):
    return [p for p in problems if p.severity == "error"]


@pytest.mark.parametrize("mode", MODES)
def test_real_manifests_pass(mode: str):
    problems = cm.check_tree(REPO, ctx=_ctx(mode))
    assert not _errors(problems), "\n".join(map(str, _errors(problems)))
    crd = [p for p in problems if p.code == "crd-schemas"]  # rules mode: the one warning saying what was left out
    assert len(crd) == (mode == "rules"), crd
    for p in problems:  # the only other warnings allowed: job modules not written yet / without build_parser()
        if p.code == "crd-schemas":
            assert "RayCluster/RayJob structure NOT validated" in p.message
            continue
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


@pytest.mark.parametrize("case, mode", FIXTURES)
def test_broken_fixture_is_rejected(case: Path, mode: str):
    problems = cm.check_path(case, _ctx(mode))
    codes = {p.code for p in _errors(problems)}
    assert codes == _expected(case), "\n".join(map(str, problems))


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                          env=None if env is None else {**os.environ, **env})


@pytest.mark.parametrize("mode", MODES)
def test_cli_exit_codes(mode: str):
    flags = ["--no-crd-schemas"] if mode == "rules" else ["--crds", str(CRD_DIR)]
    warnings = 1 if mode == "rules" else 0
    clis = (["infra/check_manifests.py"], ["-m", "infra.check_manifests"]) if mode == "rules" else \
        (["-m", "infra.check_manifests"],)  # both entry forms once (each run takes seconds)
    for cli in clis:
        ok = _cli(*cli, *flags)
        assert ok.returncode == 0, ok.stderr
        assert ok.stdout.splitlines()[-1] == f"OK: 0 error(s), {warnings} warning(s) in 4 checked path(s)", ok.stdout
    bad = _cli("infra/check_manifests.py", *flags, str(BROKEN))
    assert bad.returncode == 1
    for case in CASES:
        if mode == "crds" or case not in CRD_ONLY:
            assert f"broken_manifests/{case.name}/" in bad.stderr, f"no problem reported for {case.name}"
    assert bad.stdout.splitlines()[-1].startswith("FAILED")


def test_cli_without_crd_schemas_fails_with_one_line_saying_so(tmp_path: Path):
    """No CRD files and no --no-crd-schemas: every other check still runs, but the run is not OK."""
    env = {sc.CRDS_ENV: str(tmp_path)}  # an empty folder: as a fresh clone without infra/schemas/kuberay-*/
    res = _cli("-m", "infra.check_manifests", env=env)
    line = (f"ERROR [crd-schemas] KubeRay CRD schemas not found (looked in {tmp_path} for ray.io_rayclusters.yaml"
            " + ray.io_rayjobs.yaml): RayCluster/RayJob structure NOT validated; see infra/schemas/README.md")
    assert res.returncode == 1 and res.stderr.splitlines() == [line], res.stderr
    assert res.stdout.splitlines()[-1] == "FAILED: 1 error(s), 0 warning(s) in 4 checked path(s)", res.stdout
    # --crds names the folder on the command line (before the environment); the rules still run
    bad = _cli("-m", "infra.check_manifests", "--crds", str(tmp_path / "none"), str(BROKEN / "replicas"), env=env)
    assert bad.returncode == 1 and line.replace(str(tmp_path), str(tmp_path / "none")) in bad.stderr, bad.stderr
    assert "ERROR [replicas]" in bad.stderr, bad.stderr
    usage = _cli("-m", "infra.check_manifests", "--crds", str(tmp_path), "--no-crd-schemas")
    assert usage.returncode == 2 and "not allowed with argument" in usage.stderr, usage.stderr


def test_crd_lookup_order(tmp_path: Path, monkeypatch):
    monkeypatch.delenv(sc.CRDS_ENV, raising=False)
    sub = Path("schemas") / f"kuberay-v{sc.KUBERAY_VERSION}"
    repo = tmp_path / "repo"
    assert sc.crd_dirs(repo) == [repo / "infra" / sub, repo / "shared" / sub, tmp_path / "shared" / sub]
    ctx = cm.default_context(repo)
    assert ctx.crd_dir is None and ctx.crd_dirs == tuple(sc.crd_dirs(repo))
    problem = cm.crd_problem(ctx)
    assert problem.severity == "error" and all(str(d) in problem.message for d in ctx.crd_dirs)
    half = tmp_path / "shared" / sub  # one file only: not used (never half from one folder, half from another)
    half.mkdir(parents=True)
    (half / sc.CRDS["RayCluster"].file).write_text("x")
    assert sc.find_crds(sc.crd_dirs(repo)) is None
    (half / sc.CRDS["RayJob"].file).write_text("x")
    assert sc.find_crds(sc.crd_dirs(repo)) == half
    monkeypatch.setenv(sc.CRDS_ENV, str(tmp_path / "env"))
    assert sc.crd_dirs(repo) == [tmp_path / "env"] and sc.crd_dirs(repo, tmp_path / "cli") == [tmp_path / "cli"]
    skipped = cm.crd_problem(cm.default_context(repo, crd_schemas=False))
    assert skipped.severity == "warning" and "not used (--no-crd-schemas)" in skipped.message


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


@pytest.mark.parametrize("mode", MODES)
def test_check_docs_on_plain_objects(mode: str):
    """check_docs works on in-memory objects too (what a tool generating manifests would call)."""
    docs = rd.render(REPO / "infra/k8s/base")
    job = next(d for d in docs if d.name == "mobilewam-train")
    bad = copy.deepcopy(job.data)
    bad["spec"]["rayClusterSpec"]["workerGroupSpecs"][1]["rayStartParams"]["num-gpus"] = "2"
    problems = cm.check_docs([d for d in docs if d.kind == "PersistentVolumeClaim"] + [rd.Doc(bad, "mem")],
                             _ctx(mode))
    assert [p.code for p in _errors(problems)] == ["ray-start-params"]
    assert "num-gpus 2 must be == the container's nvidia.com/gpu limit 1" in _errors(problems)[0].message


def test_without_kubectl_nothing_is_checked_and_one_line_says_why(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))  # no kubectl on it
    assert cm.main([]) == 1
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("FAILED: kubectl not found on PATH"), (out, err)
    with pytest.raises(rd.ToolMissing, match="kubectl not found"):
        cm.check_path(REPO / "infra/k8s/base", cm.default_context(REPO))


@pytest.mark.parametrize("mode", MODES)
def test_a_missing_field_is_an_error_in_both_modes(mode: str):
    """Without the CRD schemas nothing validates a RayCluster's structure: where the rules stop at a missing
    field that is an error (``structure``), never a traceback or a pass; with them it is the schema's error."""
    docs = _base_docs()
    cluster = copy.deepcopy(next(d for d in docs if d.kind == "RayCluster").data)
    del cluster["spec"]["headGroupSpec"]
    problems = cm.check_docs([d for d in docs if d.kind == "PersistentVolumeClaim"] + [rd.Doc(cluster, "mem")],
                             _ctx(mode))
    errors = _errors(problems)
    if mode == "rules":
        assert [p.code for p in errors] == ["structure"] and "KeyError: 'headGroupSpec'" in errors[0].message, errors
    else:
        assert [p.code for p in errors] == ["schema"] and "'headGroupSpec' is a required property" in \
            errors[0].message, errors


def test_kustomize_failure_names_the_kustomization(tmp_path: Path):
    (tmp_path / "kustomization.yaml").write_text("resources: [missing.yaml]\n")
    problems = cm.check_path(tmp_path, cm.default_context(REPO))
    assert [p.code for p in problems] == ["kustomize"], problems
    assert f"{tmp_path}/kustomization.yaml: kubectl kustomize failed:" in problems[0].message
    assert "missing.yaml" in problems[0].message


def _base_docs():
    return rd.render(REPO / "infra/k8s/base")


@NEEDS_CRDS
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
                                     _ctx("crds")))
    assert {p.code for p in problems} == {code}, "\n".join(map(str, problems))
    assert message in problems[0].message, problems[0]


def test_core_kinds_are_validated_by_the_kubernetes_schemas():
    pvc = next(d for d in _base_docs() if d.kind == "PersistentVolumeClaim").data
    typo = copy.deepcopy(pvc)
    typo["spec"]["accessMode"] = typo["spec"].pop("accessModes")
    cfg = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "c"}, "data": {"n": 1}}
    unknown = {"apiVersion": "example.com/v1", "kind": "Widget", "metadata": {"name": "w"}}
    schemas = sc.schemas_for(None)  # the core kinds' schemas do not depend on the CRD files
    assert schemas.errors(pvc) == [] and schemas.errors({**cfg, "data": {"n": "1"}}) == []
    assert any("'accessMode' was unexpected" in e.message for e in schemas.errors(typo))
    assert [e.where for e in schemas.errors(cfg)] == ["data.n"]
    assert "no schema for example.com/v1 Widget" in schemas.errors(unknown)[0].message
    assert schemas.errors({"kind": "ConfigMap"})[0].message == "needs apiVersion, kind and metadata.name"


@NEEDS_CRDS
def test_a_schema_error_does_not_hide_the_rules():
    """ray-start-params: num-gpus is an integer (schema) and num-cpus 64 exceeds the pod (rule): both reported."""
    problems = _errors(cm.check_path(BROKEN / "ray-start-params", _ctx("crds")))
    messages = "\n".join(p.message for p in problems)
    assert "1 is not of type 'string'" in messages and "num-cpus 64 must be <= the container's cpu limit 16" in messages


@NEEDS_CRDS
def test_crd_files_must_be_the_kuberay_release(tmp_path: Path):
    """The release file (sha256) and a cluster's ``kubectl get crd -o yaml`` export of it (other bytes, same v1
    schema) are accepted; a file of another release (one changed byte / one changed schema field) is refused."""
    crd = sc.CRDS["RayCluster"]
    real = CRD_DIR / crd.file
    assert sc.load_crd(real, crd)["metadata"]["name"] == "rayclusters.ray.io"
    changed = tmp_path / "changed.yaml"
    text = real.read_bytes()
    field = b"apiVersion:\n            type: "
    changed.write_bytes(text.replace(field + b"string", field + b"object", 1))  # one schema field changed
    assert changed.read_bytes() != text
    with pytest.raises(rd.ToolMissing, match="neither its sha256 nor the sha256 of its v1 schema matches"):
        sc.load_crd(changed, crd)
    export = yaml.load(real.read_bytes(), Loader=rd.SAFE_LOADER)
    export["metadata"].update(resourceVersion="123", uid="u", managedFields=[{"manager": "kubectl"}])
    export["status"] = {"acceptedNames": {"kind": "RayCluster"}, "storedVersions": ["v1"]}
    exported = tmp_path / "export.yaml"
    exported.write_text(yaml.dump(export, Dumper=DUMPER, sort_keys=True, width=4096))
    assert exported.read_bytes() != real.read_bytes()
    assert sc.load_crd(exported, crd)["status"]["storedVersions"] == ["v1"]
    v1 = next(v for v in export["spec"]["versions"] if v["name"] == "v1")
    v1["schema"]["openAPIV3Schema"]["properties"]["spec"]["properties"].pop("rayVersion")
    exported.write_text(yaml.dump(export, Dumper=DUMPER))
    with pytest.raises(rd.ToolMissing, match="is not KubeRay v1.5.1's ray.io_rayclusters.yaml"):
        sc.load_crd(exported, crd)
    exported.write_text("- not a CRD\n")
    with pytest.raises(rd.ToolMissing, match="is not a CRD with a v1 schema"):
        sc.load_crd(exported, crd)


def test_pool_resources_match_the_core():
    from mobilewam.runtime.cluster import POOL_RESOURCES

    assert cm.POOL_RESOURCES == POOL_RESOURCES


def test_an_image_pinned_by_digest_passes_and_a_malformed_digest_does_not(tmp_path: Path):
    """kustomize `images: digest:` gives repo@sha256:...: the tag rule does not apply to a content-pinned image
    (it gave 23 image-tag errors), while a digest that is not sha256:<64 hex> is refused."""
    def overlay(digest: str) -> list:
        d = tmp_path / digest[-6:]
        d.mkdir()
        base = os.path.relpath(REPO / "infra/k8s/base", d)
        (d / "kustomization.yaml").write_text(
            f"resources: [{base}]\nimages:\n  - name: mobilewam/mobilewam\n    digest: {digest}\n")
        return _errors(cm.check_path(d, _ctx("rules")))

    assert not [p for p in overlay("sha256:" + "ab" * 32) if p.code == "image-tag"]
    assert {p.code for p in overlay("sha256:abc123")} == {"image-tag"}


def test_reference_policies_are_not_taken_for_relative_paths(tmp_path: Path):
    from pipeline.evaluate.policies import REFERENCE_SPECS

    assert cm.REFERENCE_POLICIES == REFERENCE_SPECS
    base = os.path.relpath(REPO / "infra/k8s/base", tmp_path)
    (tmp_path / "kustomization.yaml").write_text(
        f"resources: [{base}]\npatches:\n  - target: {{kind: RayJob, name: mobilewam-evaluate}}\n    patch: |-\n"
        "      - {op: replace, path: /spec/entrypoint, value: \"python -m jobs.evaluate --checkpoint random "
        "--checkpoint e=expert --output /mnt/shared/eval/ref --episodes 1 --runs 1\"}\n")
    assert not [p for p in _errors(cm.check_path(tmp_path, _ctx("rules"))) if p.code == "storage-path"]
