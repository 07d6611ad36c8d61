"""Teleop bags -> aligned episodes -> ``DatasetWriter`` shards; parallel over bags with Ray; resumable.

``convert_bag(path, profile, writer)``: one bag, streaming (pass 1 scan + align, pass 2 frames -> windows ->
VAE -> tar). Any bad input becomes a quarantined episode (``writer.skip_episode``) with the reason, never a
crash of the job and never a partial shard. Episode id = the bag's file / folder name without extension
(dots -> '_'); a ``split`` gap rule gives ``ID_s0``, ``ID_s1``, ...

``convert_bags(bags, ...)``: the driver creates the dataset (``overwrite`` handled once), then converts the bags
in parallel - a pool of Ray actors, each holding one VAE (a GPU each where the cluster has GPUs) and writing
its episodes straight into ``out_dir`` (episodes are independent files). This actor pool plays the role of a
Ray Data ``map_batches`` actor pool: per-bag streaming keeps memory flat, which a row-based dataset of 1+4n
frame clips would not. The driver then encodes each unique instruction once and writes the manifest.
``workers <= 1`` without Ray runs the same code in-process.
"""
from __future__ import annotations

import os
import re
import sys
import traceback
from dataclasses import dataclass, field

import numpy as np

from mobilewam.types import Episode
from pipeline.bags.align import EpisodeReject, align, alignment_error
from pipeline.bags.profiles import Profile, load_profile
from pipeline.bags.reader import BagError, BagReader, instruction_from_bag, sidecar_instruction
from pipeline.bags.sample import load_truth
from pipeline.bags.stream import fit_report, frame_stream, scan
from mobilewam.frames import FrameError
from pipeline.shards import DatasetWriter, WindowSpec


def episode_id_for(path: str) -> str:
    name = os.path.basename(str(path).rstrip("/"))
    for ext in (".bag", ".mcap"):
        if name.endswith(ext):
            name = name[: -len(ext)]
    return re.sub(r"[^A-Za-z0-9_-]", "_", name) or "bag"


@dataclass
class Plan:
    """A bag after pass 1: aligned arrays plus everything needed for pass 2."""

    path: str
    episode_id: str
    profile: Profile
    aligned: object
    instruction: str
    report: dict = field(default_factory=dict)

    def segment_ids(self) -> list[str]:
        segs = self.aligned.segments
        if len(segs) == 1 and segs[0] == (0, len(self.aligned.step_ns)):
            return [self.episode_id]
        return [f"{self.episode_id}_s{k}" for k in range(len(segs))]


def integrity(reader: BagReader) -> dict:
    """What the bag's storage let us check beyond the JPEG checks (recorded per episode)."""
    chunks = reader.storage.get("chunks")
    if chunks is not None:
        return {"payload_checksums": "mcap chunk CRC", "chunks_checked": chunks["checked"],
                "chunks_without_crc": chunks["without_crc"], "damaged": reader.problems}
    return {"payload_checksums": "none", "note": f"{reader.format} stores no checksum of message data: a "
            "corrupted byte is caught only where it breaks a JPEG's structure or decoding, or by the "
            "temporal-outlier check"}


def bag_bytes(path: str) -> int:
    """Size of a bag (a ROS2 folder: its files together): with the name, what tells one recording from another
    of the same name when a conversion resumes."""
    if not os.path.isdir(path):
        return os.path.getsize(path)
    return sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path)
               if os.path.isfile(os.path.join(path, f)))


def plan_bag(reader: BagReader, profile: Profile, instruction: str | None) -> Plan:
    where = reader.path
    streams, cams = scan(reader, profile, where)
    if reader.problems:  # MCAP chunks that failed their CRC: bad data, by the profile's rule
        desc = "; ".join(f"{p['file']} {p['reason']}" for p in reader.problems[:3])
        if profile.rules.bad_data == "reject":
            raise EpisodeReject(f"{where}: damaged storage ({desc}); rules.bad_data: drop would drop the "
                                f"damaged chunk's messages instead")
    al = align(profile, streams, cams, where)
    text = instruction_from_bag(reader, profile.instruction_topic) or sidecar_instruction(reader.path) or instruction
    if not text:
        sources = ([f"no {profile.instruction_topic} message"] if profile.instruction_topic else
                   ["no instruction_topic in the profile"])
        raise EpisodeReject(f"{where}: no instruction ({', '.join(sources)}, no "
                            f"{os.path.basename(where.rstrip('/'))}.instruction.txt beside the bag, no --instruction)")
    report = {"bag": os.path.basename(where.rstrip("/")), "bag_bytes": bag_bytes(where), "format": reader.format,
              "salvaged": reader.salvaged,
              "salvage_note": reader.note, "storage": reader.storage, "integrity": integrity(reader),
              "alignment": al.report}
    return Plan(where, episode_id_for(where), profile, al, text, report)


def _segment_frames(gen, a: int, b: int, rule: str, masked: list | None = None):
    """Steps [a, b) of the shared pass-2 generator as (frame, valid); corrupt frames: mask (each one appended
    to ``masked`` with its step and reason) or reject."""
    for t in range(a, b):
        s, img, ok, problem = next(gen)
        while s < t:  # skip steps between segments (or left by an aborted segment)
            s, img, ok, problem = next(gen)
        if problem and rule == "reject":
            for _ in range(t + 1, b):
                next(gen)
            raise EpisodeReject(problem)
        if problem and masked is not None:
            masked.append({"step": int(t), "reason": problem})
        yield img, ok


def write_plan(reader: BagReader, plan: Plan, writer: DatasetWriter, temporal_check: bool = True) -> list[dict]:
    al, prof = plan.aligned, plan.profile
    results = []
    ids = plan.segment_ids()
    todo = [not writer.is_written(i) for i in ids]  # a bag quarantined before is tried again (fixed since?)
    if plan.episode_id not in ids:  # it converts in segments now: its old bag-level quarantine record goes
        writer.forget_skipped(plan.episode_id)
    for r in al.report.get("short_segments", []):
        results.append({"episode": plan.episode_id, "note": f"dropped a {r[1] - r[0]}-step piece between gaps"})
    for i, do in zip(ids, todo):  # written before: from this very recording? (same name, another bag: refuse)
        was = ((writer.record(i) or {}).get("report") or {}).get("bag_bytes") if not do else None
        if was is not None and was != plan.report["bag_bytes"]:
            return results + [{"episode": i, "status": "skipped", "reason": (
                f"{plan.path}: {writer.out_dir} already holds {i} from another recording of this name ({was} bytes, "
                f"this one {plan.report['bag_bytes']}): rename the bag or convert into another --out")}]
    if not any(todo):
        return results + [{"episode": i, "status": "exists"} for i in ids]
    truth = load_truth(plan.path)
    H, W = writer.spec.image_hw
    for cam, rep in al.report["cameras"].items():
        if rep.get("image"):
            rep["image"] = fit_report(rep["image"], (H, W // 2))
    gen = frame_stream(reader, prof, al, writer.spec.image_hw, plan.path, temporal_check)
    try:
        for seg_id, (a, b), do in zip(ids, al.segments, todo):
            if not do:
                results.append({"episode": seg_id, "status": "exists"})
                continue
            # masked_frames fills while the frames stream; the writer stores the report when it commits
            report = dict(plan.report, segment=[a, b], start_ns=int(al.step_ns[a]), masked_frames=[])
            err = alignment_error(al, truth, (a, b)) if truth is not None else None
            if err is not None:
                report["alignment_error"] = err
            try:
                n = writer.add_stream(seg_id, al.actions[a:b], al.state[a:b],
                                      _segment_frames(gen, a, b, prof.rules.corrupt_frame, report["masked_frames"]),
                                      plan.instruction, report=report)
                results.append({"episode": seg_id, "status": "ok", "samples": n})
            except (EpisodeReject, FrameError, BagError, ValueError) as e:
                writer.skip_episode(seg_id, str(e), bag=plan.report["bag"])
                results.append({"episode": seg_id, "status": "skipped", "reason": str(e)})
    finally:
        gen.close()  # stops its decode threads now, not whenever the generator is collected
    return results


def convert_bag(path: str, profile: Profile, writer: DatasetWriter, *, instruction: str | None = None,
                salvage: bool = True, temporal_check: bool = True) -> list[dict]:
    """Convert one bag into ``writer``; returns one result dict per episode (ok / skipped / exists)."""
    eid = episode_id_for(path)
    try:
        with BagReader(path, profile, salvage=salvage) as reader:
            plan = plan_bag(reader, profile, instruction)
            return write_plan(reader, plan, writer, temporal_check)
    except (EpisodeReject, BagError, FrameError) as e:
        reason = str(e)
    except Exception as e:  # an unforeseen failure of one bag must not end the job: quarantine + traceback
        traceback.print_exc(file=sys.stderr)
        reason = f"unexpected {type(e).__name__} while converting {path}: {e}"
    if writer.is_written(eid):
        return [{"episode": eid, "status": "exists"}]
    writer.skip_episode(eid, reason, bag=os.path.basename(str(path).rstrip("/")))
    return [{"episode": eid, "status": "skipped", "reason": reason}]


def load_episodes(path: str, profile: Profile | str, image_hw: tuple[int, int] = (64, 128), *,
                  instruction: str | None = None, salvage: bool = True) -> list[Episode]:
    """In-memory form (small bags, tests): the aligned ``Episode`` per segment; head / wrist at (H, W/2)."""
    prof = load_profile(profile) if isinstance(profile, str) else profile
    H, W = image_hw
    out = []
    with BagReader(path, prof, salvage=salvage) as reader:
        plan = plan_bag(reader, prof, instruction)
        frames = list(frame_stream(reader, prof, plan.aligned, image_hw, path))
        for seg_id, (a, b) in zip(plan.segment_ids(), plan.aligned.segments):
            comp = np.stack([f[1] for f in frames[a:b]])
            problems = [f[3] for f in frames[a:b] if f[3]]
            if problems and prof.rules.corrupt_frame == "reject":
                raise EpisodeReject(problems[0])
            out.append(Episode(seg_id, comp[:, :, : W // 2].copy(), comp[:, :, W // 2:].copy(),
                               plan.aligned.actions[a:b], plan.aligned.state[a:b], plan.instruction,
                               source="real", robot=prof.name, frame_valid=np.array([f[2] for f in frames[a:b]]),
                               events={"alignment": plan.aligned.report}, meta={"step_ns": plan.aligned.step_ns[a:b]}))
    return out
