"""Fetch with decimated visual meshes, for rendering on a CPU (``robot_visual="lod"``).

On lavapipe (the CPU Vulkan driver this project renders with where there is no GPU) a 128x128 camera costs
~0.7 us per robot triangle (``benchmarks/bench_render.py``): Fetch's visual meshes hold ~128k triangles against
~3k for the whole procedural scene, so they are 85 % of a render and rendering is 81 % of a demonstration's
time. This builds a copy of ManiSkill's Fetch whose *visual* meshes keep ``keep`` (default 0.2) of their
faces by quadric edge collapse (``fast_simplification``); collision meshes, links, joints, inertia and the
self-collision exclusions (the ``.srdf``) are untouched, so the physics is identical (tested) and only the
pictures differ: edges move by about a pixel at 128x128.

    lod_urdf(keep=0.2) -> path of the decimated URDF (built once into the cache folder, then reused)

COLLADA meshes are rewritten in place (positions, normals and the index list replaced; materials, textures and
everything else kept verbatim); their corners keep a source texture coordinate (``_corner_sources``) and get
crease-aware normals (``_crease_normals``). STL meshes (coloured by the URDF) are decimated as plain meshes.
The build is deterministic, takes ~20 s, and lands atomically (temp folder, then rename), so simulation workers
may race for it. Cache: ``$MOBILEWAM_CACHE`` or ``~/.cache/mobilewam``, one folder per version, ``keep`` and
source URDF.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile

import numpy as np

LOD_VERSION = 1
DEFAULT_KEEP = 0.2  # fraction of each visual mesh's faces kept
MIN_FACES = 150  # meshes smaller than this are copied as they are
MERGE_TOL = 1e-4  # m: vertices this close are one vertex for the decimation
AGG = 7  # fast_simplification's aggressiveness (its default)


def _fetch_dir() -> str:
    from mani_skill import PACKAGE_ASSET_DIR

    return os.path.join(PACKAGE_ASSET_DIR, "robots", "fetch")


def cache_root() -> str:
    return os.environ.get("MOBILEWAM_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "mobilewam")


def lod_urdf(keep: float = DEFAULT_KEEP, cache_dir: str | None = None) -> str:
    """Path of Fetch's URDF with decimated visual meshes (``keep`` of their faces), building it if needed."""
    keep = float(keep)
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"robot LOD keep must be in (0, 1], got {keep}")
    src = os.path.join(_fetch_dir(), "fetch.urdf")
    with open(src, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:10]
    out = os.path.join(cache_dir or cache_root(), f"fetch_lod_v{LOD_VERSION}_k{keep:g}_{digest}")
    urdf = os.path.join(out, "fetch_lod.urdf")
    if os.path.exists(urdf):
        return urdf
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=os.path.basename(out) + ".tmp", dir=os.path.dirname(out))
    try:
        _build(src, tmp, out, keep)
        os.chmod(tmp, 0o755)  # mkdtemp's folder is private; the cache is not
        try:
            os.rename(tmp, out)
        except OSError:  # another worker finished first: theirs is the same build
            if not os.path.exists(urdf):
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return urdf


def _build(src_urdf: str, out: str, final: str, keep: float) -> None:
    """Meshes and URDF into ``out``; the URDF names them by absolute path in ``final`` (where ``out`` is renamed to:
    ManiSkill resolves relative mesh paths against Fetch's own asset folder)."""
    base = os.path.dirname(src_urdf)
    with open(src_urdf) as f:
        text = f.read()
    built: dict[str, str] = {}

    def visual(m: re.Match) -> str:
        block = m.group(0)
        fm = re.search(r'filename="([^"]+)"', block)
        if fm is None:
            return block
        rel = fm.group(1)
        if rel not in built:
            built[rel] = os.path.join(final, os.path.basename(_decimate_file(os.path.join(base, rel), out, keep)))
        return block.replace(f'filename="{rel}"', f'filename="{built[rel]}"')

    text = re.sub(r"<visual>.*?</visual>", visual, text, flags=re.S)
    # every other mesh (collision) keeps its source file, now by absolute path
    text = re.sub(r'filename="(?!/)([^"]+)"', lambda m: f'filename="{os.path.join(base, m.group(1))}"', text)
    with open(os.path.join(out, "fetch_lod.urdf"), "w") as f:
        f.write(text)
    # ManiSkill reads the self-collision exclusions from the .srdf beside the URDF: without it the links collide
    shutil.copyfile(os.path.splitext(src_urdf)[0] + ".srdf", os.path.join(out, "fetch_lod.srdf"))


def _decimate_file(path: str, out: str, keep: float) -> str:
    import trimesh

    name = os.path.splitext(os.path.basename(path))[0]
    if path.lower().endswith(".dae"):
        dst = os.path.join(out, name + ".dae")
        with open(path) as f:
            text = f.read()
        with open(dst, "w") as f:
            f.write(_decimate_dae(text, keep, path))
        for image in re.findall(r"<init_from>([^<]+\.(?:png|jpg|jpeg))</init_from>", text, flags=re.I):
            if os.path.exists(os.path.join(os.path.dirname(path), image)):  # textures, beside the mesh as before
                shutil.copyfile(os.path.join(os.path.dirname(path), image), os.path.join(out, os.path.basename(image)))
        return dst
    # STL: no material of its own (the URDF's <material> colours it, as before)
    meshes = [_decimate_mesh(g, keep) for g in trimesh.load(path, force="scene").dump()]
    dst = os.path.join(out, name + ".stl")
    trimesh.util.concatenate(meshes).export(dst)
    return dst


def _floats(text: str, array_id: str) -> tuple[re.Match, np.ndarray]:
    m = re.search(rf'(<float_array id="{re.escape(array_id)}" count=")(\d+)(">)([^<]*)(</float_array>)', text)
    if m is None:
        raise ValueError(f"no float_array {array_id}")
    return m, np.array(m.group(4).split(), np.float64)


def _decimate_dae(text: str, keep: float, where: str) -> str:
    """A COLLADA file (one triangle primitive, Blender's layout: shared positions, per-face normals, per-corner
    texture coordinates) with its geometry decimated; materials, images and everything else kept verbatim.
    Corners get crease-aware normals (``_crease_normals``: the source's many flat faces imitated smooth
    surfaces) and keep a source texture coordinate (``_corner_sources``)."""
    prim = re.search(r"<(polylist|triangles) ([^>]*)count=\"(\d+)\"([^>]*)>(.*?)</\1>", text, flags=re.S)
    if prim is None or len(re.findall(r"<(?:polylist|triangles) ", text)) != 1:
        raise ValueError(f"{where}: expected one <polylist> or <triangles> primitive")
    kind, body = prim.group(1), prim.group(5)
    inputs = {m.group(1): (m.group(2), int(m.group(3))) for m in
              re.finditer(r'<input semantic="(\w+)" source="#([^"]+)" offset="(\d+)"', body)}
    stride = max(o for _, o in inputs.values()) + 1
    if kind == "polylist" and set(re.search(r"<vcount>([^<]*)</vcount>", body).group(1).split()) != {"3"}:
        raise ValueError(f"{where}: polylist with non-triangle polygons")
    idx = np.array(re.search(r"<p>([^<]*)</p>", body).group(1).split(), np.int64).reshape(-1, stride)  # corners
    vert_src = re.search(rf'<vertices id="{re.escape(inputs["VERTEX"][0])}">\s*<input semantic="POSITION" '
                         r'source="#([^"]+)"', text).group(1)
    _, pos = _floats(text, vert_src + "-array")
    pos = pos.reshape(-1, 3)
    vidx = idx[:, inputs["VERTEX"][1]]
    tcol = inputs["TEXCOORD"][1] if "TEXCOORD" in inputs else None
    uv = None
    if tcol is not None:
        _, uv = _floats(text, inputs["TEXCOORD"][0] + "-array")
        uv = uv.reshape(-1, 2)[idx[:, tcol]]  # (3F, 2) per source corner
    # decimate on positions merged within MERGE_TOL
    key = np.round(pos / MERGE_TOL).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    merged, inv = pos[first], inv.reshape(-1)
    corner_v = inv[vidx]  # (3F,) merged vertex of each source corner
    faces = corner_v.reshape(-1, 3)
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    n = len(faces)
    if n <= MIN_FACES:
        return text
    target = max(MIN_FACES, int(round(keep * n)))
    import fast_simplification

    reduction = float(np.clip(1.0 - target / max(int(ok.sum()), 1), 0.0, 0.99))
    _, _, collapses = fast_simplification.simplify(merged, faces[ok], target_reduction=reduction, agg=AGG,
                                                   return_collapses=True)
    pts, new_faces, mapping = fast_simplification.replay_simplification(merged, faces[ok], collapses)
    pts, new_faces, mapping = np.asarray(pts), np.asarray(new_faces, np.int64), np.asarray(mapping, np.int64)
    nf = len(new_faces)
    e1, e2 = pts[new_faces[:, 1]] - pts[new_faces[:, 0]], pts[new_faces[:, 2]] - pts[new_faces[:, 0]]
    fn = np.cross(e1, e2)
    area = np.linalg.norm(fn, axis=1)  # (F',) twice the face areas
    fn /= np.maximum(area[:, None], 1e-12)  # (F', 3) face normals
    cols = np.zeros((nf * 3, stride), np.int64)
    cols[:, inputs["VERTEX"][1]] = new_faces.reshape(-1)
    if "NORMAL" in inputs:
        cn = _crease_normals(new_faces, fn, area)
        cols[:, inputs["NORMAL"][1]] = np.arange(nf * 3)
    if tcol is not None:
        # candidates: source corners, keyed by the decimated vertex their position ended in
        src = _corner_sources(uv, corner_v, mapping, new_faces)  # (3F',) source corner per new corner
        cols[:, tcol] = idx[src, tcol]
    out = _replace_floats(text, vert_src + "-array", pts)
    if "NORMAL" in inputs:
        out = _replace_floats(out, inputs["NORMAL"][0] + "-array", cn)
    new_body = re.sub(r"<p>[^<]*</p>", "<p>" + " ".join(map(str, cols.reshape(-1))) + "</p>", body)
    if kind == "polylist":
        new_body = re.sub(r"<vcount>[^<]*</vcount>", "<vcount>" + " ".join(["3"] * nf) + "</vcount>", new_body)
    prim = re.search(r"<(polylist|triangles) ([^>]*)count=\"(\d+)\"([^>]*)>(.*?)</\1>", out, flags=re.S)
    out = (out[:prim.start()] + f'<{kind} {prim.group(2)}count="{nf}"{prim.group(4)}>{new_body}</{kind}>'
           + out[prim.end():])
    return out


def _crease_normals(faces: np.ndarray, fn: np.ndarray, area: np.ndarray, crease_deg: float = 35.0) -> np.ndarray:
    """(3F, 3) corner normals: the area-weighted mean of the normals of the faces round the corner's vertex that
    lie within ``crease_deg`` of the corner's own face (smooth over the fine tessellation the source's many
    flat faces imitated, sharp at real edges)."""
    cos = np.cos(np.radians(crease_deg))
    corner_v = faces.reshape(-1)
    corner_f = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(corner_v, kind="stable")
    starts = np.searchsorted(corner_v[order], np.arange(corner_v.max() + 2))
    out = np.empty((len(corner_v), 3))
    weighted = fn * area[:, None]
    for v in range(corner_v.max() + 1):
        cs = order[starts[v]:starts[v + 1]]
        if len(cs) == 0:
            continue
        fs = corner_f[cs]
        near = (fn[fs] @ fn[fs].T) > cos  # (k, k): faces round v on the same side of a crease
        acc = near.astype(np.float64) @ weighted[fs]
        out[cs] = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)
    return out


def _replace_floats(text: str, array_id: str, values: np.ndarray) -> str:
    m, _ = _floats(text, array_id)
    flat = " ".join(f"{x:.7g}" for x in values.reshape(-1))
    text = text[:m.start()] + m.group(1) + str(values.size) + m.group(3) + flat + m.group(5) + text[m.end():]
    return re.sub(rf'(<accessor source="#{re.escape(array_id)}" count=")\d+(")',
                  lambda a: a.group(1) + str(len(values)) + a.group(2), text)


def _decimate_mesh(g, keep: float):
    """One trimesh.Trimesh without texture (an STL) -> its decimated copy, smooth normals."""
    import fast_simplification
    import trimesh

    n = len(g.faces)
    if n <= MIN_FACES or keep >= 1.0:
        return g.copy()
    key = np.round(np.asarray(g.vertices, np.float64) / MERGE_TOL).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    faces = inv.reshape(-1)[np.asarray(g.faces)]
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    reduction = float(np.clip(1.0 - max(MIN_FACES, round(keep * n)) / max(int(ok.sum()), 1), 0.0, 0.99))
    pts, new_faces = fast_simplification.simplify(np.asarray(g.vertices, np.float64)[first], faces[ok],
                                                  target_reduction=reduction, agg=AGG)
    return trimesh.Trimesh(np.asarray(pts), np.asarray(new_faces, np.int64), process=False)


def _corner_sources(uv: np.ndarray, inv: np.ndarray, mapping: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3F,) a source corner for every corner of the decimated faces (whose texture coordinate it takes).
    ``uv`` (Nc, 2) per source corner, ``inv`` (Nc,) the merged vertex of each source corner, ``mapping`` merged
    vertex -> decimated vertex. Candidates per decimated vertex: the source corners that collapsed into it (one
    per distinct texture coordinate); per face the combination (a candidate of corner 0, the nearest candidates
    of corners 1 and 2 in texture space) with the smallest spread, so no face straddles a seam of the atlas."""
    new_of_src = mapping[inv]  # (Vsrc,) decimated vertex each source vertex ended in
    order = np.argsort(new_of_src, kind="stable")
    starts = np.searchsorted(new_of_src[order], np.arange(mapping.max() + 2))
    cand = []
    for v in range(mapping.max() + 1):
        idx = order[starts[v]:starts[v + 1]]
        _, keep = np.unique(np.round(uv[idx], 5), axis=0, return_index=True)
        cand.append(idx[np.sort(keep)])
    out = np.zeros(len(faces) * 3, np.int64)
    for f, (a, b, c) in enumerate(faces):
        ca, cb, cc = cand[a], cand[b], cand[c]
        if len(ca) == 1 and len(cb) == 1 and len(cc) == 1:
            out[3 * f:3 * f + 3] = ca[0], cb[0], cc[0]
            continue
        best, pick = np.inf, None
        for ia in ca:
            ib = cb[np.argmin(((uv[cb] - uv[ia]) ** 2).sum(1))]
            ic = cc[np.argmin(((uv[cc] - uv[ia]) ** 2).sum(1))]
            spread = np.abs(uv[ib] - uv[ia]).sum() + np.abs(uv[ic] - uv[ia]).sum() + np.abs(uv[ic] - uv[ib]).sum()
            if spread < best:
                best, pick = spread, (ia, ib, ic)
        out[3 * f:3 * f + 3] = pick
    return out
