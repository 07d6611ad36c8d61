"""Which LeRobot features are the head camera, the wrist camera, the state and the action (a LeRobot profile).

The robot-profile idea of ``pipeline.bags.profiles`` for LeRobot datasets: a small YAML (shipped ones in
``pipeline/lerobot/profiles/``, or a path) names the feature keys and, per state / action component, the
dimensions it takes by their info.json names, in the order the model wants them::

    name: arx_lift2                      # the robot name written into the shards (same as its bag profile)
    cameras: {head: observation.images.head, wrist: observation.images.wrist}
    state:
      - {key: observation.state, names: [joint1, joint2, ...]}   # these dims, by name, in this order
      - {key: observation.base_velocity}                         # the whole feature
    action:
      - {key: action, names: [...]}
    state_dim: 10
    action_dim: 10

``resolve(mapping, folder)`` checks it against the dataset (keys exist, cameras are video features, named
dimensions exist, dims add up) and gives the index arrays. Without a profile, ``from_dataset`` takes the mapping
from ``meta/mobilewam.json`` (written by ``export-lerobot``) or infers it from info.json when that is
unambiguous: features ``observation.state`` and ``action``, and exactly two camera features of which one name
says head (head, front, top, high, main, scene, base, overhead) and the other wrist (wrist, hand, gripper, eef).
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from mobilewam.runtime.files import read_named_yaml
from pipeline.lerobot.format import NUMERIC, LeRobotFolder, feature_names

PROFILE_DIR = os.path.join(os.path.dirname(__file__), "profiles")
SIDECAR = "meta/mobilewam.json"  # written by export-lerobot; LeRobot ignores unknown files in meta/
HEAD_WORDS = ("head", "front", "top", "high", "main", "scene", "base", "overhead")
WRIST_WORDS = ("wrist", "hand", "gripper", "eef")


class MappingError(ValueError):
    pass


@dataclass
class Part:
    key: str
    names: list[str] | None = None  # None: the whole feature


@dataclass
class Mapping:
    name: str
    head: str
    wrist: str
    state: list[Part]
    action: list[Part]
    state_dim: int | None = None
    action_dim: int | None = None
    source: str = "profile"  # profile | sidecar | info.json

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        def parts(ps):
            return " + ".join(p.key + (f"[{', '.join(p.names)}]" if p.names else "") for p in ps)
        return (f"mapping ({self.source}) robot={self.name}: head={self.head} wrist={self.wrist} "
                f"state={parts(self.state)} action={parts(self.action)}")


@dataclass
class Resolved:
    """A mapping checked against one dataset: which columns to read and which dims to take."""

    mapping: Mapping
    columns: list[str]
    state_idx: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (column, dims)
    action_idx: list[tuple[str, np.ndarray]] = field(default_factory=list)
    state_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)

    def take(self, rows: dict[str, np.ndarray], which: str) -> np.ndarray:
        idx = self.state_idx if which == "state" else self.action_idx
        cols = [np.asarray(rows[c], np.float32).reshape(len(rows[c]), -1)[:, d] for c, d in idx]
        return np.concatenate(cols, axis=1)  # (T, d)


def _parts(raw, where: str) -> list[Part]:
    if not isinstance(raw, list) or not raw:
        raise MappingError(f"{where}: expected a non-empty list of {{key, names?}}")
    out = []
    for i, d in enumerate(raw):
        if isinstance(d, str):
            d = {"key": d}
        if not isinstance(d, dict) or "key" not in d or set(d) - {"key", "names"}:
            raise MappingError(f"{where}[{i}]: expected {{key: FEATURE, names: [..]}} (names optional), got {d!r}")
        names = d.get("names")
        if names is not None and (not isinstance(names, list) or not all(isinstance(n, str) for n in names)):
            raise MappingError(f"{where}[{i}].names: expected a list of dimension names")
        out.append(Part(str(d["key"]), names))
    return out


def parse_mapping(raw: dict, where: str, source: str = "profile") -> Mapping:
    if not isinstance(raw, dict):
        raise MappingError(f"{where}: a LeRobot profile is a mapping, got {type(raw).__name__}")
    extra = set(raw) - {"name", "cameras", "state", "action", "state_dim", "action_dim", "source"}
    if extra:
        raise MappingError(f"{where}: unknown field(s) {sorted(extra)}")
    cams = raw.get("cameras")
    if not isinstance(cams, dict) or set(cams) != {"head", "wrist"}:
        raise MappingError(f"{where}.cameras: need exactly head and wrist feature keys, got {cams!r}")
    for k in ("name", "state", "action"):
        if k not in raw:
            raise MappingError(f"{where}: missing required field {k!r}")
    dims = {k: raw.get(k) for k in ("state_dim", "action_dim")}
    for k, v in dims.items():
        if v is not None and (not isinstance(v, int) or v < 1):
            raise MappingError(f"{where}.{k}: expected a positive integer, got {v!r}")
    return Mapping(str(raw["name"]), str(cams["head"]), str(cams["wrist"]), _parts(raw["state"], f"{where}.state"),
                   _parts(raw["action"], f"{where}.action"), dims["state_dim"], dims["action_dim"], source)


def load_mapping(name_or_path: str) -> Mapping:
    raw, path = read_named_yaml(name_or_path, PROFILE_DIR, "LeRobot profile", MappingError)
    return parse_mapping(raw, path)


def _camera_role(key: str) -> str | None:
    words = key.lower().replace("observation.images.", "").replace("-", "_").replace(".", "_").split("_")
    head = any(w in HEAD_WORDS for w in words)
    wrist = any(w in WRIST_WORDS for w in words)
    return "head" if head and not wrist else "wrist" if wrist and not head else None


def from_dataset(folder: LeRobotFolder) -> Mapping:
    """The mapping of a dataset given no profile: its mobilewam sidecar, else an unambiguous info.json."""
    sidecar = folder.path(SIDECAR)
    if os.path.isfile(sidecar):
        with open(sidecar) as f:
            try:
                doc = json.load(f)
            except json.JSONDecodeError as e:
                raise MappingError(f"{sidecar}: not valid JSON ({e})") from e
        if "mapping" not in doc:
            raise MappingError(f"{sidecar}: lacks 'mapping'")
        return parse_mapping(doc["mapping"], sidecar, source="sidecar")
    where = folder.path("meta/info.json")
    cams = [k for k, ft in folder.features.items() if ft["dtype"] == "video"]
    images = [k for k, ft in folder.features.items() if ft["dtype"] == "image"]
    if len(cams) < 2:  # no profile can help: say what the dataset has and what is needed
        have = (f"video features {cams}" if cams else "no video feature") + \
            (f" and image features {images} (frames stored as images, not videos)" if images else "")
        raise MappingError(f"{where}: {have}; conversion needs two cameras stored as videos (a head and a wrist "
                           f"view{', e.g. re-encode the image features as videos' if images else ''})")
    problems = [f"no '{k}' feature" for k in ("observation.state", "action") if k not in folder.features]
    roles = {k: _camera_role(k) for k in cams}
    heads, wrists = [k for k, r in roles.items() if r == "head"], [k for k, r in roles.items() if r == "wrist"]
    if len(cams) != 2 or len(heads) != 1 or len(wrists) != 1:
        problems.append(f"camera features {cams} are not one head camera and one wrist camera by name")
    if problems:
        raise MappingError(f"{where}: cannot infer the head / wrist / state / action mapping ({'; '.join(problems)}); "
                           f"pass --robot with a LeRobot profile (shipped: "
                           f"{sorted(f[:-5] for f in os.listdir(PROFILE_DIR) if f.endswith('.yaml'))}, or a YAML path)")
    name = folder.robot_type or "lerobot"
    return Mapping(str(name), heads[0], wrists[0], [Part("observation.state")], [Part("action")], source="info.json")


def _indices(folder: LeRobotFolder, parts: list[Part], what: str, where: str) -> tuple[list, list[str]]:
    idx, names_out = [], []
    for p in parts:
        ft = folder.features.get(p.key)
        if ft is None:
            raise MappingError(f"{where}: {what} feature {p.key!r} is not in info.json (features: "
                               f"{', '.join(folder.features)})")
        shape = list(ft["shape"])
        if ft["dtype"] not in NUMERIC or len(shape) != 1:
            raise MappingError(f"{where}: {what} feature {p.key!r} must be a 1-D number vector, info.json has "
                               f"{ft['dtype']} {shape}")
        have = feature_names(ft)
        if p.names is None:
            idx.append((p.key, np.arange(shape[0])))
            names_out += have if have and len(have) == shape[0] else [f"{p.key}_{i}" for i in range(shape[0])]
            continue
        if have is None or len(have) != shape[0]:
            raise MappingError(f"{where}: {what} feature {p.key!r} has no per-dimension names in info.json, the "
                               f"profile selects {p.names}: list no names to take the whole feature")
        missing = [n for n in p.names if n not in have]
        if missing:
            raise MappingError(f"{where}: {what} dimension(s) {missing} are not among {p.key!r}'s names {have}")
        twice = sorted({n for n in p.names if have.count(n) > 1})
        if twice:
            raise MappingError(f"{where}: {what} dimension name(s) {twice} appear more than once in {p.key!r}'s "
                               f"names {have}: ambiguous; list no names to take the whole feature")
        idx.append((p.key, np.array([have.index(n) for n in p.names])))
        names_out += p.names
    return idx, names_out


def resolve(mapping: Mapping, folder: LeRobotFolder) -> Resolved:
    where = f"{folder.root} (profile {mapping.name}, from {mapping.source})"
    for role, key in (("head", mapping.head), ("wrist", mapping.wrist)):
        ft = folder.features.get(key)
        if ft is None:
            raise MappingError(f"{where}: {role} camera {key!r} is not in info.json (video features: "
                               f"{folder.video_keys})")
        if ft["dtype"] != "video":
            raise MappingError(f"{where}: {role} camera {key!r} is {ft['dtype']}, only video features are supported")
    if mapping.head == mapping.wrist:
        raise MappingError(f"{where}: head and wrist are the same feature")
    s_idx, s_names = _indices(folder, mapping.state, "state", where)
    a_idx, a_names = _indices(folder, mapping.action, "action", where)
    for what, names, want in (("state", s_names, mapping.state_dim), ("action", a_names, mapping.action_dim)):
        if want is not None and len(names) != want:
            raise MappingError(f"{where}: the {what} parts give {len(names)} dims, the profile says {what}_dim {want}")
    cols = list(dict.fromkeys([k for k, _ in s_idx + a_idx]))
    return Resolved(mapping, cols, s_idx, a_idx, s_names, a_names)
