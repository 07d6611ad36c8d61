"""Robot profiles: YAML (``yaml.safe_load``) describing which topics feed the observation, state and action.

Shipped: ``arx_lift2`` and ``fetch_mshab`` (``pipeline/bags/profiles/*.yaml``; each documents its vector
layouts). ``load_profile(name_or_path)`` validates everything and raises ``ProfileError`` naming the file and
the field. The user guide with every field and a worked example is ``docs/bags.md``. Schema:

  name, control_rate_hz
  cameras: {head: {topic, type [, aspect, jpeg_max_upscale]}, wrist: {...}}
                                     type: sensor_msgs/msg/CompressedImage | Image;
                                     aspect: stretch (default) | letterbox | crop;
                                     jpeg_max_upscale: 1 (default: full detail) .. 8, a speed switch (docs/bags.md)
  instruction_topic: optional std_msgs/String topic
  custom_msgs: {pkg/msg/Type: path/to/Type.msg}              relative to the YAML file
  streams: {NAME: {topic, type, align: interp | hold, max_gap_s (interp), max_age_s (hold)}}
  joint_groups: {GROUP: [joint names]}                        for JointState streams (matched by name)
  action / state: ordered components, each {stream, group [, value: position|velocity|effort]} or
                  {stream, field: dotted.path [, size: N]}; action components may add
                  derive: target | delta [, lead_steps: N]   (the measured value N steps later, or its change)
  action_dim, state_dim: checked against the components
  rules: camera_max_offset (control periods), gap: reject|split|mask, bad_data: reject|drop,
         corrupt_frame: reject|mask, min_segment_s, max_stamp_skew_s
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field

from mobilewam.runtime.files import read_named_yaml

PROFILE_DIR = os.path.join(os.path.dirname(__file__), "profiles")
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
ASPECTS = ("stretch", "letterbox", "crop")
DERIVES = ("target", "delta")
JOINT_STATE = "sensor_msgs/msg/JointState"


class ProfileError(ValueError):
    pass


def ros2_type(name: str) -> str:
    """'sensor_msgs/Image' (ROS1) or 'sensor_msgs/msg/Image' -> 'sensor_msgs/msg/Image'."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


@dataclass
class StreamSpec:
    topic: str
    type: str
    align: str = "interp"
    max_gap_s: float = 0.1
    max_age_s: float = 0.2
    aspect: str = "stretch"  # cameras: how an image of another aspect ratio fills its half of the composite
    jpeg_max_upscale: float = 1.0  # cameras: a JPEG may decode at reduced DCT scale the fit upscales by <= this


@dataclass
class Component:
    stream: str
    group: str | None = None
    field: str | None = None
    value: str = "position"
    size: int = 1
    derive: str | None = None  # action only: "target" = the value lead_steps later, "delta" = its change
    lead_steps: int = 1


@dataclass
class Rules:
    camera_max_offset: float = 0.5
    gap: str = "reject"
    bad_data: str = "reject"
    corrupt_frame: str = "reject"
    min_segment_s: float = 1.0
    max_stamp_skew_s: float = 2.0


@dataclass
class Profile:
    name: str
    control_rate_hz: float
    cameras: dict[str, StreamSpec]
    streams: dict[str, StreamSpec]
    joint_groups: dict[str, list[str]]
    action: list[Component]
    state: list[Component]
    action_dim: int
    state_dim: int
    rules: Rules = field(default_factory=Rules)
    instruction_topic: str | None = None
    custom_msgs: dict[str, str] = field(default_factory=dict)  # type name -> .msg text
    source: str = ""

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.control_rate_hz))

    def component_size(self, c: Component) -> int:
        return len(self.joint_groups[c.group]) if c.group else c.size

    @property
    def action_lead_steps(self) -> int:
        """Steps of future a derived action needs (0: every action is a recorded command)."""
        return max((c.lead_steps for c in self.action if c.derive), default=0)

    def custom_types(self) -> dict:
        from rosbags.typesys import get_types_from_msg

        types: dict = {}
        for name, text in self.custom_msgs.items():
            try:
                types.update(get_types_from_msg(text, name))
            except Exception as e:  # rosbags raises its own parse errors
                raise ProfileError(f"{self.source}: custom message {name} does not parse: {e}") from e
        return types

    def typestore(self):
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS2_HUMBLE)
        ts.register(self.custom_types())
        return ts

    def topics(self) -> dict[str, str]:
        """Every topic the profile reads -> expected ROS2 type name."""
        t = {c.topic: c.type for c in self.cameras.values()}
        t.update({s.topic: s.type for s in self.streams.values()})
        return t

    def to_dict(self) -> dict:
        """As recorded in ``dataset.json``; ``jpeg_max_upscale`` only where it is not the default 1, so datasets
        begun before the field existed still resume."""
        d = asdict(self)
        for group in ("cameras", "streams"):
            for spec in d[group].values():
                if spec.get("jpeg_max_upscale") == 1.0:
                    del spec["jpeg_max_upscale"]
        return d


def _need(d: dict, key: str, where: str, kind=None):
    if not isinstance(d, dict) or key not in d:
        raise ProfileError(f"{where}: missing required field '{key}'")
    v = d[key]
    if kind is not None and not isinstance(v, kind):
        raise ProfileError(f"{where}.{key}: expected {getattr(kind, '__name__', kind)}, got {type(v).__name__}")
    return v


def _number(d: dict, key: str, default: float, where: str) -> float:
    """A finite number (YAML int or float, not a bool) or the default when absent."""
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProfileError(f"{where}.{key}: expected a number, got {v!r}")
    return float(v)


def _integer(d: dict, key: str, default: int, where: str) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
        raise ProfileError(f"{where}.{key}: expected a whole number, got {v!r}")
    return int(v)


def _string(d: dict, key: str, default: str | None, where: str) -> str | None:
    v = d.get(key, default)
    if v is not None and not isinstance(v, str):
        raise ProfileError(f"{where}.{key}: expected a string, got {v!r}")
    return v


def _stream(d: dict, where: str, camera: bool) -> StreamSpec:
    if not isinstance(d, dict):
        raise ProfileError(f"{where}: expected a mapping {{topic, type, ...}}, got {d!r}")
    allowed = {"topic", "type", "align", "max_gap_s", "max_age_s"} | ({"aspect", "jpeg_max_upscale"} if camera
                                                                     else set())
    extra = set(d) - allowed
    if extra:
        raise ProfileError(f"{where}: unknown field(s) {sorted(extra)} (allowed: {sorted(allowed)})")
    s = StreamSpec(topic=_need(d, "topic", where, str), type=ros2_type(_need(d, "type", where, str)),
                   align=_string(d, "align", "interp", where), max_gap_s=_number(d, "max_gap_s", 0.1, where),
                   max_age_s=_number(d, "max_age_s", 0.2, where), aspect=_string(d, "aspect", "stretch", where),
                   jpeg_max_upscale=_number(d, "jpeg_max_upscale", 1.0, where))
    if not 1.0 <= s.jpeg_max_upscale <= 8.0:
        raise ProfileError(f"{where}.jpeg_max_upscale: must be in [1, 8] (1: full detail; 2: a 1/2-scale JPEG "
                           f"decode may be upscaled up to 2x into the slot), got {s.jpeg_max_upscale}")
    if camera and s.type not in IMAGE_TYPES:
        raise ProfileError(f"{where}.type: camera type must be one of {IMAGE_TYPES}, got {s.type}")
    if s.aspect not in ASPECTS:
        raise ProfileError(f"{where}.aspect: must be one of {ASPECTS}, got {s.aspect!r}")
    if s.align not in ("interp", "hold"):
        raise ProfileError(f"{where}.align: must be interp or hold, got {s.align!r}")
    if s.max_gap_s <= 0 or s.max_age_s <= 0:
        raise ProfileError(f"{where}: max_gap_s and max_age_s must be > 0")
    return s


def _component(d: dict, where: str, streams: dict, groups: dict, action: bool) -> Component:
    if not isinstance(d, dict):
        raise ProfileError(f"{where}: expected a mapping, got {d!r}")
    allowed = {"stream", "group", "field", "value", "size"} | ({"derive", "lead_steps"} if action else set())
    extra = set(d) - allowed
    if extra:
        hint = " (derive / lead_steps are for action components)" if extra & {"derive", "lead_steps"} else ""
        raise ProfileError(f"{where}: unknown field(s) {sorted(extra)}{hint}")
    c = Component(stream=_need(d, "stream", where, str), group=_string(d, "group", None, where),
                  field=_string(d, "field", None, where), value=_string(d, "value", "position", where),
                  size=_integer(d, "size", 1, where), derive=_string(d, "derive", None, where),
                  lead_steps=_integer(d, "lead_steps", 1, where))
    if c.derive is not None and c.derive not in DERIVES:
        raise ProfileError(f"{where}.derive: must be one of {DERIVES}, got {c.derive!r}")
    if c.derive is None and "lead_steps" in d:
        raise ProfileError(f"{where}.lead_steps: only with derive: target | delta")
    if not 1 <= c.lead_steps <= 100:
        raise ProfileError(f"{where}.lead_steps must be in [1, 100] control steps, got {c.lead_steps}")
    if c.stream not in streams:
        raise ProfileError(f"{where}.stream: {c.stream!r} is not one of the streams {sorted(streams)}")
    if (c.group is None) == (c.field is None):
        raise ProfileError(f"{where}: give exactly one of 'group' (JointState by name) or 'field'")
    if c.group is not None and "size" in d:
        raise ProfileError(f"{where}.size: only for 'field' components (a group's size is its number of joints)")
    if c.field is not None and "value" in d:
        raise ProfileError(f"{where}.value: only for 'group' components (JointState position / velocity / effort);"
                           f" a 'field' component reads the field it names")
    if c.field is not None and not c.field.strip("."):
        raise ProfileError(f"{where}.field: expected a dotted field path such as twist.linear.x, got {c.field!r}")
    if c.group is not None:
        if c.group not in groups:
            raise ProfileError(f"{where}.group: {c.group!r} is not in joint_groups {sorted(groups)}")
        if streams[c.stream].type != JOINT_STATE:
            raise ProfileError(f"{where}: 'group' needs a {JOINT_STATE} stream, {c.stream} is "
                               f"{streams[c.stream].type}")
        if c.value not in ("position", "velocity", "effort"):
            raise ProfileError(f"{where}.value: must be position, velocity or effort, got {c.value!r}")
    if c.size < 1:
        raise ProfileError(f"{where}.size must be >= 1")
    return c


def parse_profile(raw: dict, source: str = "<profile>") -> Profile:
    if not isinstance(raw, dict):
        raise ProfileError(f"{source}: a profile is a YAML mapping, got {type(raw).__name__}")
    known = {"name", "control_rate_hz", "cameras", "streams", "joint_groups", "action", "state", "action_dim",
             "state_dim", "rules", "instruction_topic", "custom_msgs"}
    if set(raw) - known:
        raise ProfileError(f"{source}: unknown top-level field(s) {sorted(set(raw) - known)}")
    _need(raw, "control_rate_hz", source)
    rate = _number(raw, "control_rate_hz", 0.0, source)
    if not 0 < rate <= 1000:
        raise ProfileError(f"{source}.control_rate_hz must be in (0, 1000], got {rate}")
    cams = _need(raw, "cameras", source, dict)
    if set(cams) != {"head", "wrist"}:
        raise ProfileError(f"{source}.cameras: need exactly 'head' and 'wrist', got {sorted(cams)}")
    cameras = {k: _stream(v, f"{source}.cameras.{k}", True) for k, v in cams.items()}
    streams = {k: _stream(v, f"{source}.streams.{k}", False)
               for k, v in _need(raw, "streams", source, dict).items()}
    groups = raw.get("joint_groups", {}) or {}
    if not isinstance(groups, dict):
        raise ProfileError(f"{source}.joint_groups: expected a mapping GROUP: [joint names]")
    for g, names in groups.items():
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ProfileError(f"{source}.joint_groups.{g}: expected a non-empty list of joint names")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ProfileError(f"{source}.joint_groups.{g}: joint(s) {twice} listed more than once")
    custom = {}
    base = os.path.dirname(os.path.abspath(source)) if os.path.exists(source) else PROFILE_DIR
    custom_raw = raw.get("custom_msgs") or {}
    if not isinstance(custom_raw, dict):
        raise ProfileError(f"{source}.custom_msgs: expected a mapping pkg/msg/Type: path/to/Type.msg, got "
                           f"{type(custom_raw).__name__}")
    for tname, rel in custom_raw.items():
        if not isinstance(tname, str) or not isinstance(rel, str):
            raise ProfileError(f"{source}.custom_msgs: expected pkg/msg/Type: path/to/Type.msg (strings), got "
                               f"{tname!r}: {rel!r}")
        path = rel if os.path.isabs(rel) else os.path.join(base, rel)
        if not os.path.isfile(path):
            raise ProfileError(f"{source}.custom_msgs.{tname}: .msg file {path} not found")
        with open(path) as f:
            custom[ros2_type(tname)] = f.read()
    parts = {}
    for key in ("action", "state"):
        items = _need(raw, key, source, list)
        if not items:
            raise ProfileError(f"{source}.{key}: needs at least one component")
        parts[key] = [_component(d, f"{source}.{key}[{i}]", streams, groups, key == "action")
                      for i, d in enumerate(items)]
    rules_raw = raw.get("rules", {}) or {}
    if not isinstance(rules_raw, dict):
        raise ProfileError(f"{source}.rules: expected a mapping (gap: ..., bad_data: ...), got {rules_raw!r}")
    unknown = sorted(set(rules_raw) - set(Rules.__dataclass_fields__))
    if unknown:
        raise ProfileError(f"{source}.rules: unknown field(s) {unknown}")
    w, dflt = f"{source}.rules", Rules()
    rules = Rules(**{k: (_number(rules_raw, k, getattr(dflt, k), w) if isinstance(getattr(dflt, k), float)
                         else _string(rules_raw, k, getattr(dflt, k), w)) for k in Rules.__dataclass_fields__})
    if rules.min_segment_s < 0 or rules.max_stamp_skew_s <= 0:
        raise ProfileError(f"{source}.rules: min_segment_s must be >= 0 and max_stamp_skew_s > 0 seconds, got "
                           f"{rules.min_segment_s} and {rules.max_stamp_skew_s}")
    for name, allowed in (("gap", ("reject", "split", "mask")), ("bad_data", ("reject", "drop")),
                          ("corrupt_frame", ("reject", "mask"))):
        if getattr(rules, name) not in allowed:
            raise ProfileError(f"{source}.rules.{name}: must be one of {allowed}, got {getattr(rules, name)!r}")
    if not 0 < rules.camera_max_offset <= 0.5:
        raise ProfileError(f"{source}.rules.camera_max_offset must be in (0, 0.5] control periods")
    prof = Profile(name=_need(raw, "name", source, str), control_rate_hz=float(rate), cameras=cameras,
                   streams=streams, joint_groups=groups, action=parts["action"], state=parts["state"],
                   action_dim=_integer(raw, "action_dim", _need(raw, "action_dim", source), source),
                   state_dim=_integer(raw, "state_dim", _need(raw, "state_dim", source), source), rules=rules,
                   instruction_topic=_string(raw, "instruction_topic", None, source) or None, custom_msgs=custom,
                   source=source)
    for key, dim in (("action", prof.action_dim), ("state", prof.state_dim)):
        total = sum(prof.component_size(c) for c in getattr(prof, key))
        if total != dim:
            raise ProfileError(f"{source}: {key} components add up to {total} values, {key}_dim says {dim}")
    prof.custom_types()  # parse check
    return prof


def load_profile(name_or_path: str) -> Profile:
    """A shipped profile name (``arx_lift2``, ``fetch_mshab``) or a YAML file path."""
    raw, path = read_named_yaml(name_or_path, PROFILE_DIR, "robot profile", ProfileError)
    return parse_profile(raw, path)
