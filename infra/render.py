"""Turn a manifest path into Kubernetes objects: kustomizations through the real kustomize, YAML files as they are.

A directory with a ``kustomization.yaml`` is rendered by ``kubectl kustomize DIR`` (kubectl >= 1.27 bundles
Kustomize v5; this project's machine image ships kubectl 1.32 with Kustomize v5.5.0). Without kubectl nothing can
be checked: ``kubectl()`` raises ``ToolMissing`` with one line saying so, it never falls back to anything else.
"""
from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

KUSTOMIZATION_NAMES = ("kustomization.yaml", "kustomization.yml", "Kustomization")
SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's safe loader where built (~10x faster)


class ToolMissing(RuntimeError):
    """A tool the checker cannot work without (kubectl, a schema file); the message is one line."""


class RenderError(ValueError):
    """A kustomization kustomize refuses, or a YAML file that does not parse; the message names the path."""


@dataclass
class Doc:
    """One Kubernetes object and where it came from (the kustomization or ``file#index``)."""

    data: dict[str, Any]
    source: str

    @property
    def kind(self) -> str:
        return str(self.data.get("kind", "?"))

    @property
    def name(self) -> str:
        return str((self.data.get("metadata") or {}).get("name", "?"))

    @property
    def ident(self) -> str:
        return f"{self.kind}/{self.name}"


def find_kustomization(directory: Path) -> Path | None:
    return next((directory / n for n in KUSTOMIZATION_NAMES if (directory / n).is_file()), None)


def kubectl() -> str:
    """The kubectl executable; ToolMissing if there is none on PATH."""
    exe = shutil.which("kubectl")
    if exe is None:
        raise ToolMissing("kubectl not found on PATH: the manifests are rendered with `kubectl kustomize` "
                          "(kubectl >= 1.27, Kustomize v5); install kubectl, nothing was checked")
    return exe


def render(directory: Path) -> list[Doc]:
    """``kubectl kustomize DIRECTORY`` as objects; RenderError with kustomize's own message if it fails."""
    kfile = find_kustomization(directory)
    if kfile is None:
        raise RenderError(f"{directory}: no kustomization.yaml")
    run = subprocess.run([kubectl(), "kustomize", str(directory)], capture_output=True, text=True, timeout=120)
    if run.returncode != 0:
        err = run.stderr.strip()
        m = re.search(r'err="(.*)"\s*$', err, re.S)  # klog form: E... run.go:72] "command failed" err="..."
        raise RenderError(f"{kfile}: kubectl kustomize failed: {(m.group(1) if m else err) or 'no message'}")
    return _parse(run.stdout, f"{kfile} (kubectl kustomize)", numbered=False)


def unmatched_patch_targets(directory: Path, docs: list[Doc]) -> list[str]:
    """The patches of ``directory``'s kustomization whose ``target`` (kind, name: a regex as in kustomize) selects
    none of its rendered objects. kustomize applies such a patch to nothing without a word: a misspelt target
    in an overlay would leave the base's sizes in place."""
    kfile = find_kustomization(directory)
    if kfile is None:
        return []
    patches = (yaml.safe_load(kfile.read_text()) or {}).get("patches") or []
    out = []
    for i, p in enumerate(patches):
        t = p.get("target") or {}
        if not t or set(t) - {"kind", "name"}:  # no target, or selectors beyond kind / name: not checked here
            continue
        if not any((not t.get("kind") or d.kind == t["kind"]) and (not t.get("name") or
                   re.fullmatch(str(t["name"]), d.name)) for d in docs):
            out.append(f"{kfile}: patches[{i}] (target {t}) matches no object, so kustomize applies it to nothing")
    return out


def load_yaml_file(path: Path) -> list[Doc]:
    """All non-empty documents of one YAML file; RenderError on bad YAML."""
    return _parse(path.read_text(), str(path), numbered=True)


def _parse(text: str, source: str, numbered: bool) -> list[Doc]:
    try:
        docs = list(yaml.load_all(text, Loader=SAFE_LOADER))
    except yaml.YAMLError as e:
        raise RenderError(f"{source}: not valid YAML: {e}") from e
    out = []
    for i, d in enumerate(docs):
        if d is None:
            continue
        if not isinstance(d, dict):
            raise RenderError(f"{source}#{i}: a manifest must be a mapping, got {type(d).__name__}")
        out.append(Doc(d, f"{source}#{i}" if numbered else source))
    return out
