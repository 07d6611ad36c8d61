"""Closed-loop evaluation on a local Ray (2 CPUs, one session per module): the reference policies through
`mobilewam eval` on 2 env actors (expert >> random, a well-formed table and JSON), fault tolerance (an actor
killed mid-run changes no per-episode result), and the shared batching policy actor with a debug checkpoint."""
from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.slow

SUBTASK = "pick_bowl"  # the scripted expert succeeds after ~80-100 control steps
ARGS = ["--suite", "procedural", "--subtask", SUBTASK, "--runs", "2", "--episodes", "3", "--max-steps", "120",
        "--workers", "2", "--no-progress"]


@pytest.fixture(scope="module")
def reference_eval(ray_session, tmp_path_factory):
    """`mobilewam eval --checkpoint expert --references random` on 2 env actors."""
    from jobs.cli import main

    out = tmp_path_factory.mktemp("eval")
    assert main(["eval", "--checkpoint", "expert", "--references", "random", *ARGS, "--out", str(out)]) == 0
    return out


def test_reference_policies_table_and_json(reference_eval):
    from jobs.sweep_report import load_results

    out = reference_eval
    summ = {n: json.loads((out / n / "summary.json").read_text()) for n in ("expert", "random")}
    exp = summ["expert"]["metrics"]["success_at_end"]["mean"]["mean"]
    rnd = summ["random"]["metrics"]["success_at_end"]["mean"]["mean"]
    assert exp >= 80.0 and rnd <= 10.0, (exp, rnd)  # expert >> random
    # per-episode JSON: every protocol episode exactly once, with seed, success, events, length
    for name in ("expert", "random"):
        eps = json.loads((out / name / "episodes.json").read_text())["episodes"]
        assert len(eps) == 2 * 3 and len({e["key"] for e in eps}) == 6
        assert len({e["seed"] for e in eps}) == 6 and all(e["seed"] >= 1_500_000_000 for e in eps)
        assert {e["worker"] for e in eps} == {"w0", "w1"}  # both env actors did work
        for e in eps:
            assert 1 <= e["length"] <= 120 and e["events"]["kind"] == "pick"
            assert (e["failure"] is None) == e["success_at_end"]
    # the random policy calls its policy once per 4-step chunk, the closed-loop expert every step
    eps = {n: json.loads((out / n / "episodes.json").read_text())["episodes"] for n in ("expert", "random")}
    assert all(e["policy_calls"] == -(-e["length"] // 4) for e in eps["random"])
    assert all(e["policy_calls"] == e["length"] for e in eps["expert"])
    # results.json (schema 1) for the sweep launcher, and the Table 1 markdown
    res = load_results(str(out / "results.json"))
    assert res["suite"] == "procedural" and res["runs"] == 2 and set(res["subtasks"]) == {SUBTASK}
    assert res["mean"]["success_at_end"]["mean"] == pytest.approx(exp / 100)
    table = (out / "table.md").read_text()
    assert "| Subtask | expert (ref) | random (ref) |" in table and "| Pick Bowl |" in table
    assert "| **Mean** |" in table
    tax = summ["random"]["taxonomy"]
    assert tax["subtasks"][SUBTASK]["failed"] == sum(not e["success_at_end"] for e in eps["random"])


@pytest.fixture(scope="module")
def pool(ray_session):
    from pipeline.evaluate.actors import PoolConfig, WorkerPool

    p = WorkerPool("procedural", PoolConfig(workers=2))
    try:
        yield p
    finally:
        p.shutdown()


def _protocol():
    from pipeline.evaluate.eval_protocol import EvalProtocol

    return EvalProtocol(suite="procedural", subtasks=(SUBTASK,), episodes=3, max_steps=120, runs=2)


def test_killed_actor_gives_identical_results(reference_eval, pool):
    """Kill a busy env actor after the first finished episode: its episode re-runs elsewhere, none twice,
    and every per-episode outcome equals the undisturbed run's."""
    from pipeline.evaluate.actors import PoolStats
    from pipeline.evaluate.closed_loop import EpisodeResult

    undisturbed = {e["key"]: EpisodeResult(**e) for e in
                   json.loads((reference_eval / "expert" / "episodes.json").read_text())["episodes"]}
    pool.stats = PoolStats()
    killed: list[str] = []

    def kill_one(record, p):
        if not killed:
            victim = next(w for w in p.workers if w != record["worker"])  # busy with its own episode
            killed.append(victim)
            p.kill(victim)

    pool.set_policy("expert", "expert")
    got = pool.run_episodes(_protocol().episode_specs(), on_result=kill_one, progress=None)
    assert killed and pool.stats.dead_workers == killed
    assert len(pool.stats.rerun_episodes) == 1 and pool.stats.duplicates_ignored == 0
    rerun = got[pool.stats.rerun_episodes[0]]
    assert rerun["attempt"] == 2 and rerun["worker"] != killed[0]
    assert set(got) == set(undisturbed)
    for key, rec in got.items():
        assert EpisodeResult(**rec).outcome() == undisturbed[key].outcome(), key


def test_interrupted_evaluation_resumes_without_rerunning(pool, tmp_path):
    """A driver that dies after 2 of 6 episodes: the rerun runs only the other 4, and a third call runs none."""
    from pipeline.evaluate.run import parse_entries, run_sweep

    entries = parse_entries(["random"])
    seen: list[str] = []

    def crash(record, p):
        seen.append(record["key"])
        if len(seen) == 2:
            raise KeyboardInterrupt("driver stopped")

    with pytest.raises(KeyboardInterrupt):
        run_sweep(_protocol(), entries, str(tmp_path), pool=pool, on_result=crash, progress=False)
    assert len((tmp_path / "random" / "partial.jsonl").read_text().splitlines()) == 2
    again: list[str] = []
    summary = run_sweep(_protocol(), entries, str(tmp_path), pool=pool, progress=False,
                        on_result=lambda r, p: again.append(r["key"]))["random"]
    assert len(again) == 4 and not set(again) & set(seen)
    assert summary["run_stats"]["resumed_episodes"] == 2 and summary["episodes"] == 6
    assert not (tmp_path / "random" / "partial.jsonl").exists()
    third: list[str] = []
    run_sweep(_protocol(), entries, str(tmp_path), pool=pool, progress=False, on_result=lambda r, p: third.append(r))
    assert third == []
    with pytest.raises(ValueError, match="another protocol"):
        from pipeline.evaluate.eval_protocol import EvalProtocol

        run_sweep(EvalProtocol(subtasks=(SUBTASK,), episodes=2, runs=1), entries, str(tmp_path), pool=pool)


def test_shared_policy_actor_with_debug_checkpoint(pool, tmp_path):
    """A deployment checkpoint served by one batching policy actor to the 2 env actors (rendered cameras)."""
    from mobilewam.deploy_checkpoint import write_random_checkpoint
    from pipeline.evaluate.actors import PoolStats
    from pipeline.evaluate.eval_protocol import EvalProtocol

    ckpt = write_random_checkpoint(tmp_path / "ck", preset="debug", seed=0)
    protocol = EvalProtocol(suite="procedural", subtasks=("open_drawer",), episodes=2, max_steps=8, runs=1)
    pool.stats = PoolStats()
    pool.set_policy(str(ckpt), "debug", mode="shared")
    got = pool.run_episodes(protocol.episode_specs(), progress=None)
    stats = pool.stats.policy_actor
    assert stats["calls"] == 2 * 2  # 2 episodes x 8 steps / H = 4 per call
    assert 1 <= stats["batches"] <= 4 and stats["max_batch"] <= 2
    assert sorted(r["length"] for r in got.values()) == [8, 8]
    assert all(r["policy_calls"] == 2 and r["policy"] == "debug" for r in got.values())
    pool.set_policy("random", "random")  # the policy actor goes away with the shared policy
    assert pool.policy_actor is None


def test_pool_at_another_camera_resolution_is_refused(pool, tmp_path):
    """The pool's env actors render at 128x128 (WorkerPool's default): a protocol at 64x64 must not run on them."""
    from pipeline.evaluate.eval_protocol import EvalProtocol
    from pipeline.evaluate.run import parse_entries, run_sweep

    assert pool.obs_hw == (128, 128)
    at64 = EvalProtocol(suite="procedural", subtasks=(SUBTASK,), episodes=1, max_steps=8, runs=1, obs_hw=(64, 64))
    with pytest.raises(ValueError, match=r"renders robot_visual='full' at \(128, 128\), the protocol asks for 'full' "
                                         r"at \(64, 64\)"):
        run_sweep(at64, parse_entries(["random"]), str(tmp_path / "out"), pool=pool, progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything is written (protocol.json included)
