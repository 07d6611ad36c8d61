"""A minimal kustomize: renders this project's overlays without the kustomize binary.

Supported kustomization fields (anything else is refused with the file named, never ignored):
``apiVersion``, ``kind``, ``resources`` (YAML files and kustomization directories), ``namespace``,
``labels`` (``pairs``, metadata only), ``images`` (``name`` -> ``newName`` / ``newTag``, any ``containers``
list at any depth, as kustomize does) and ``patches`` (``path`` or inline ``patch``, with a ``target`` of
``kind`` / ``name`` / ``namespace``; a YAML list is an RFC 6902 JSON patch with add / remove / replace / test,
a mapping is an RFC 7386 merge patch). ``tests/unit/test_manifests.py`` compares the output with
``kubectl kustomize`` where that is installed.
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

KUSTOMIZATION_NAMES = ("kustomization.yaml", "kustomization.yml", "Kustomization")
SUPPORTED_FIELDS = {"apiVersion", "kind", "resources", "namespace", "labels", "images", "patches"}


class KustomizeError(ValueError):
    """A kustomization or patch this resolver cannot apply; the message names the file."""


@dataclass
class Doc:
    """One rendered Kubernetes object and where it came from (``file#index``, plus the overlays applied)."""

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
    for name in KUSTOMIZATION_NAMES:
        if (directory / name).is_file():
            return directory / name
    return None


def load_yaml_file(path: Path) -> list[Doc]:
    """All non-empty documents of a YAML file (``yaml.safe_load_all``); raises KustomizeError on bad YAML."""
    try:
        docs = list(yaml.safe_load_all(path.read_text()))
    except yaml.YAMLError as e:
        raise KustomizeError(f"{path}: not valid YAML: {e}") from e
    out = []
    for i, d in enumerate(docs):
        if d is None:
            continue
        if not isinstance(d, dict):
            raise KustomizeError(f"{path}#{i}: a manifest must be a mapping, got {type(d).__name__}")
        out.append(Doc(d, f"{path}#{i}"))
    return out


def render(directory: Path) -> list[Doc]:
    """Render the kustomization in ``directory`` (recursively through its ``resources``)."""
    kfile = find_kustomization(directory)
    if kfile is None:
        raise KustomizeError(f"{directory}: no kustomization.yaml")
    try:
        k = yaml.safe_load(kfile.read_text()) or {}
    except yaml.YAMLError as e:
        raise KustomizeError(f"{kfile}: not valid YAML: {e}") from e
    if not isinstance(k, dict):
        raise KustomizeError(f"{kfile}: must be a mapping")
    unknown = sorted(set(k) - SUPPORTED_FIELDS)
    if unknown:
        raise KustomizeError(f"{kfile}: unsupported kustomization field(s) {unknown}; this resolver supports "
                             f"{sorted(SUPPORTED_FIELDS)}")
    docs: list[Doc] = []
    for res in k.get("resources") or []:
        p = (directory / str(res)).resolve()
        if p.is_dir():
            docs.extend(render(p))
        elif p.is_file():
            docs.extend(load_yaml_file(p))
        else:
            raise KustomizeError(f"{kfile}: resource {res!r} does not exist ({p})")
    for i, patch in enumerate(k.get("patches") or []):
        _apply_patch_entry(docs, patch, kfile, i)
    if k.get("namespace"):
        for d in docs:
            d.data.setdefault("metadata", {})["namespace"] = str(k["namespace"])
    for j, lab in enumerate(k.get("labels") or []):
        if set(lab) - {"pairs", "includeSelectors", "includeTemplates"} or lab.get("includeSelectors") \
                or lab.get("includeTemplates"):
            raise KustomizeError(f"{kfile}: labels[{j}]: only `pairs` (metadata labels) is supported")
        for d in docs:
            d.data.setdefault("metadata", {}).setdefault("labels", {}).update(
                {str(a): str(b) for a, b in (lab.get("pairs") or {}).items()})
    for img in k.get("images") or []:
        if "name" not in img or set(img) - {"name", "newName", "newTag"}:
            raise KustomizeError(f"{kfile}: images entries need `name` and only newName/newTag are supported")
        for d in docs:
            _set_images(d.data, img)
    return docs


def _apply_patch_entry(docs: list[Doc], entry: dict, kfile: Path, i: int) -> None:
    where = f"{kfile}: patches[{i}]"
    if not isinstance(entry, dict) or set(entry) - {"path", "patch", "target"}:
        raise KustomizeError(f"{where}: needs `path` or `patch` and an optional `target` (got {entry!r})")
    if "path" in entry:
        ppath = kfile.parent / str(entry["path"])
        if not ppath.is_file():
            raise KustomizeError(f"{where}: patch file {entry['path']!r} does not exist")
        text, psource = ppath.read_text(), str(ppath)
    elif "patch" in entry:
        text, psource = str(entry["patch"]), where
    else:
        raise KustomizeError(f"{where}: needs `path` or `patch`")
    try:
        patch = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise KustomizeError(f"{psource}: not valid YAML: {e}") from e
    target = entry.get("target")
    if target is None and isinstance(patch, dict):  # a merge patch names its own target
        target = {"kind": patch.get("kind"), "name": (patch.get("metadata") or {}).get("name")}
    if not isinstance(target, dict):
        raise KustomizeError(f"{where}: a JSON patch needs a `target`")
    bad = set(target) - {"kind", "name", "namespace"}
    if bad:
        raise KustomizeError(f"{where}: unsupported target field(s) {sorted(bad)}")
    matched = [d for d in docs if _matches(d, target)]
    if not matched:
        raise KustomizeError(f"{where}: target {target} matches no resource")
    for d in matched:
        try:
            if isinstance(patch, list):
                d.data = json_patch(d.data, patch)
            elif isinstance(patch, dict):
                d.data = merge_patch(d.data, {k: v for k, v in patch.items() if k not in ("apiVersion", "kind")})
            else:
                raise KustomizeError("a patch must be a list (JSON patch) or a mapping (merge patch)")
        except (KustomizeError, KeyError, IndexError, ValueError) as e:
            raise KustomizeError(f"{psource}: cannot patch {d.ident}: {e}") from e
        d.source += f" + {psource}"


def _matches(d: Doc, target: dict) -> bool:
    for key, actual in (("kind", d.kind), ("name", d.name),
                        ("namespace", (d.data.get("metadata") or {}).get("namespace", ""))):
        want = target.get(key)
        if want is not None and not re.fullmatch(str(want), str(actual)):
            return False
    return True


def _set_images(node: Any, img: dict) -> None:
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("containers", "initContainers") and isinstance(value, list):
                for c in value:
                    if isinstance(c, dict) and isinstance(c.get("image"), str):
                        c["image"] = _rewrite_image(c["image"], img)
            _set_images(value, img)
    elif isinstance(node, list):
        for v in node:
            _set_images(v, img)


def _rewrite_image(image: str, img: dict) -> str:
    name, sep, tag = image.rpartition(":")
    if not sep or "/" in tag:  # no tag (the colon belonged to a registry port)
        name, tag = image, ""
    if name != img["name"]:
        return image
    name = str(img.get("newName", name))
    tag = str(img.get("newTag", tag))
    return f"{name}:{tag}" if tag else name


# ------------------------------------------------------------------------------------------- patches
def _pointer(path: str) -> list[str]:
    if path == "":
        return []
    if not path.startswith("/"):
        raise KustomizeError(f"JSON pointer {path!r} must start with '/'")
    return [p.replace("~1", "/").replace("~0", "~") for p in path[1:].split("/")]


def _child(node: Any, key: str, path: str) -> Any:
    if isinstance(node, dict):
        if key not in node:
            raise KustomizeError(f"path {path!r}: no key {key!r}")
        return node[key]
    if isinstance(node, list):
        if not key.isdigit() or int(key) >= len(node):
            raise KustomizeError(f"path {path!r}: bad list index {key!r} (length {len(node)})")
        return node[int(key)]
    raise KustomizeError(f"path {path!r}: {key!r} is inside a scalar")


def json_patch(doc: dict, ops: list[dict]) -> dict:
    """Apply an RFC 6902 patch (add / remove / replace / test) to a copy of ``doc``."""
    doc = copy.deepcopy(doc)
    for op in ops:
        if not isinstance(op, dict) or "op" not in op or "path" not in op:
            raise KustomizeError(f"bad JSON patch operation {op!r}")
        kind, path = op["op"], str(op["path"])
        parts = _pointer(path)
        if not parts:
            raise KustomizeError("patching the document root is not supported")
        parent = doc
        for key in parts[:-1]:
            parent = _child(parent, key, path)
        last = parts[-1]
        if kind == "test":
            if _child(parent, last, path) != op.get("value"):
                raise KustomizeError(f"test failed at {path!r}")
        elif kind == "remove":
            _child(parent, last, path)
            del parent[int(last) if isinstance(parent, list) else last]
        elif kind in ("add", "replace"):
            if "value" not in op:
                raise KustomizeError(f"{kind} at {path!r} has no value")
            value = copy.deepcopy(op["value"])
            if isinstance(parent, dict):
                if kind == "replace":
                    _child(parent, last, path)
                parent[last] = value
            elif isinstance(parent, list):
                if kind == "add":
                    idx = len(parent) if last == "-" else int(last)
                    if idx > len(parent):
                        raise KustomizeError(f"path {path!r}: index {idx} past the end")
                    parent.insert(idx, value)
                else:
                    _child(parent, last, path)
                    parent[int(last)] = value
            else:
                raise KustomizeError(f"path {path!r}: parent is a scalar")
        else:
            raise KustomizeError(f"JSON patch op {kind!r} is not supported (add, remove, replace, test)")
    return doc


def merge_patch(target: Any, patch: Any) -> Any:
    """RFC 7386 merge patch: mappings merge recursively, ``null`` deletes, anything else replaces."""
    if not isinstance(patch, dict):
        return copy.deepcopy(patch)
    out = copy.deepcopy(target) if isinstance(target, dict) else {}
    for key, value in patch.items():
        if value is None:
            out.pop(key, None)
        else:
            out[key] = merge_patch(out.get(key), value)
    return out
