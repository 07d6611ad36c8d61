"""``robot_visual="lod"``: Fetch with decimated visual meshes renders nearly the same pictures on the same physics.

Stated bounds: the decimated visual meshes keep at most ``keep`` of each source mesh's faces (plus the small-mesh
floor); collision meshes and the self-collision exclusions are the source's; under the same actions the joint
positions are bit-identical to the full robot's; both cameras' pictures differ (the LOD is in use) but stay
within PSNR 22 dB of the full robot's (measured 26.9 dB at the reset of this seed, edges about a pixel off).
"""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

from pipeline.sim import envs as E
from pipeline.sim import robot_lod as R


def _faces_in_dae(path: str) -> int:
    with open(path) as f:
        return int(re.search(r"<(?:polylist|triangles) [^>]*count=\"(\d+)\"", f.read()).group(1))


@pytest.mark.slow
def test_lod_build_decimates_visuals_only_and_is_reused(tmp_path):
    urdf = R.lod_urdf(0.2, cache_dir=str(tmp_path))
    src = os.path.join(R._fetch_dir(), "fetch.urdf")
    text, source = open(urdf).read(), open(src).read()
    visuals = re.findall(r"<visual>.*?</visual>", text, flags=re.S)
    vis_files = [re.search(r'filename="([^"]+)"', v).group(1) for v in visuals if "filename" in v]
    assert vis_files and all(f.startswith(os.path.dirname(urdf)) and os.path.exists(f) for f in vis_files)
    # collision meshes: the source's files, in the same order
    strip = lambda t: re.sub(r"<visual>.*?</visual>", "", t, flags=re.S)  # noqa: E731
    coll = re.findall(r'filename="([^"]+)"', strip(text))
    assert coll == [os.path.join(os.path.dirname(src), f) for f in re.findall(r'filename="([^"]+)"', strip(source))]
    assert os.path.exists(os.path.splitext(urdf)[0] + ".srdf")
    meshes = os.path.join(os.path.dirname(src), "fetch_description", "meshes")
    checked = 0
    for f in vis_files:
        if f.endswith(".dae"):
            n_src, n_lod = _faces_in_dae(os.path.join(meshes, os.path.basename(f))), _faces_in_dae(f)
            assert n_lod <= max(R.MIN_FACES, 0.2 * n_src) + 2, (f, n_src, n_lod)
            checked += 1
    assert checked >= 10
    mtime = os.path.getmtime(urdf)
    assert R.lod_urdf(0.2, cache_dir=str(tmp_path)) == urdf and os.path.getmtime(urdf) == mtime  # reused


def test_robot_visual_is_validated():
    from pipeline.evaluate.eval_protocol import EvalProtocol

    with pytest.raises(ValueError, match="robot_visual"):
        E.make_env("pick_bowl", robot_visual="low")
    with pytest.raises(ValueError, match="robot_visual"):
        EvalProtocol(subtasks=("pick_bowl",), robot_visual="low")
    with pytest.raises(ValueError, match="robot_visual"):
        EvalProtocol(suite="mshab", subtasks=("pick_bowl",), robot_visual="lod")


def test_dataset_profile_names_the_lod_robot_and_keeps_full_datasets_resumable(tmp_path):
    from pipeline.sim.generate import GenSettings, dataset_profile

    full = dataset_profile(GenSettings(out_dir=str(tmp_path)))
    lod = dataset_profile(GenSettings(out_dir=str(tmp_path), robot_visual="lod"))
    assert "robot_visual" not in full  # the profile datasets written before the switch recorded
    assert lod == {**full, "robot_visual": "lod"}  # so a lod dataset is never resumed as a full one
    with pytest.raises(ValueError, match="robot_visual"):
        GenSettings(out_dir=str(tmp_path), robot_visual="lod", suite="mshab")


@pytest.mark.slow
def test_lod_robot_same_physics_close_pictures():
    full = E.make_env("pick_bowl", seed=3)
    lod = E.make_env("pick_bowl", seed=3, robot_visual="lod")
    assert type(lod.unwrapped.agent).__name__ == "FetchLOD" and E.env_kwargs_json(lod)["robot_visual"] == "lod"
    rng = np.random.default_rng(0)
    for _ in range(6):
        a = rng.uniform(-1, 1, full.action_space.shape).astype(np.float32)
        full.step(a)
        lod.step(a)
    q_full = full.unwrapped.agent.robot.get_qpos().numpy()
    np.testing.assert_array_equal(lod.unwrapped.agent.robot.get_qpos().numpy(), q_full)
    pictures = list(zip(E.render_cameras(full), E.render_cameras(lod)))  # (head, head'), (wrist, wrist')
    assert any(not np.array_equal(a, b) for a, b in pictures), "the LOD robot renders exactly the full one"
    for a, b in pictures:
        mse = float(np.mean((a.astype(np.float64) - b) ** 2))
        assert mse == 0 or 10 * np.log10(255 ** 2 / mse) > 22.0
    full.close()
    lod.close()
