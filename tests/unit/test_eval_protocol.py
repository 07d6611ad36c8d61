"""Evaluation protocol: seeds (fixed, unique, disjoint from training), episode budget, statistics."""
import math

import pytest

from pipeline.evaluate.eval_protocol import (EVAL_SEED_RANGE, SEED_ORDER, SEED_RULE, TRAIN_SEED_RANGE, EvalProtocol,
                                             check_disjoint, eval_seed, mean_std, policy_seed, success_stats)


def _records(protocol, rate_fn):
    """Episode e of (run, subtask) succeeds at the end iff e < n = rate_fn(run, subtask); episode n succeeds
    once only (it lost success before the end)."""
    out = []
    for s in protocol.episode_specs():
        n = rate_fn(s.run, s.subtask)
        out.append({"key": s.key, "run": s.run, "subtask": s.subtask, "index": s.index, "seed": s.seed,
                    "success_once": s.index <= n, "success_at_end": s.index < n})
    return out


def test_seeds_fixed_unique_and_disjoint_from_training():
    p = EvalProtocol(subtasks=("pick_apple", "open_drawer", "close_drawer"), episodes=40, runs=3)
    specs = p.episode_specs()
    assert len(specs) == p.total_episodes == 3 * 3 * 40
    seeds = [s.seed for s in specs]
    assert len(set(seeds)) == len(seeds)
    assert len({s.key for s in specs}) == len(specs)
    assert all(EVAL_SEED_RANGE[0] <= x < EVAL_SEED_RANGE[1] for x in seeds)
    assert all(not TRAIN_SEED_RANGE[0] <= x < TRAIN_SEED_RANGE[1] for x in seeds)
    # the seed of an episode depends only on (run, subtask position, index): re-building gives the same
    assert [s.seed for s in EvalProtocol(subtasks=p.subtasks, episodes=40, runs=3).episode_specs()] == seeds
    # and runs are independent: no seed repeats across runs
    by_run = [{s.seed for s in specs if s.run == r} for r in range(3)]
    assert not (by_run[0] & by_run[1]) and not (by_run[1] & by_run[2])
    with pytest.raises(ValueError, match="overlap the training seed range"):
        check_disjoint([eval_seed(0, 0, 0), 12345])


def test_a_subtask_gets_the_same_seeds_alone_as_in_the_full_table():
    from pipeline.evaluate.sim_adapter import MSHAB_SUBTASKS
    from pipeline.sim.envs import SUBTASKS

    assert tuple(SUBTASKS) == tuple(MSHAB_SUBTASKS) == SEED_ORDER  # both suites, Table 1's order
    full = {(s.run, s.subtask, s.index): s.seed for s in EvalProtocol(subtasks=SEED_ORDER, episodes=5).episode_specs()}
    for subset in (("close_drawer",), ("place_bowl", "pick_bowl"), ("open_drawer", "pick_apple")):
        for s in EvalProtocol(subtasks=subset, episodes=5).episode_specs():
            assert s.seed == full[(s.run, s.subtask, s.index)], (subset, s.key)
    assert EvalProtocol(subtasks=("close_drawer",), episodes=1).episode_specs()[0].seed == eval_seed(0, 6, 0)
    with pytest.raises(ValueError, match="no evaluation seed block"):
        EvalProtocol(subtasks=("stack_cubes",))


def test_first_episode_gives_fresh_seeds_of_the_same_blocks():
    """Other evaluation seeds: ``first_episode`` N runs episodes N.. of every (run, subtask) seed block, so
    N = 50 after a 50-episode table shares no seed with it, while keys and indices still count from 0."""
    base = dict(subtasks=("pick_bowl", "close_drawer"), episodes=50, runs=3)
    table = EvalProtocol(**base).episode_specs()
    fresh = EvalProtocol(**base, first_episode=50).episode_specs()
    assert not {s.seed for s in table} & {s.seed for s in fresh}
    assert [(s.key, s.index) for s in fresh] == [(s.key, s.index) for s in table]
    longer = {(s.run, s.subtask, s.index): s.seed for s in EvalProtocol(**{**base, "episodes": 100}).episode_specs()}
    assert all(s.seed == longer[(s.run, s.subtask, s.index + 50)] for s in fresh)  # the same blocks, further on
    assert EvalProtocol(**base, first_episode=7).episode_specs()[0].seed == eval_seed(0, 3, 7)
    assert EvalProtocol.from_dict(EvalProtocol(**base, first_episode=7).to_dict()).first_episode == 7
    for bad in (-1, 100_000 - 49):
        with pytest.raises(ValueError, match="first_episode must be in"):
            EvalProtocol(**base, first_episode=bad)


def test_protocol_records_its_seed_rule():
    p = EvalProtocol(subtasks=("pick_apple",), episodes=2)
    d = p.to_dict()
    assert d["seed_rule"] == SEED_RULE
    assert EvalProtocol.from_dict(d) == p


def test_policy_seed_depends_on_episode_and_step_only():
    a = policy_seed(eval_seed(0, 1, 2), 8)
    assert a == policy_seed(eval_seed(0, 1, 2), 8)
    assert len({policy_seed(eval_seed(0, 1, 2), t) for t in range(0, 200, 4)}) == 50
    assert policy_seed(eval_seed(1, 1, 2), 8) != a
    assert 0 <= a < 2 ** 63


@pytest.mark.parametrize("bad, msg", [
    (dict(subtasks=()), "at least one subtask"),
    (dict(subtasks=("a", "a")), "duplicate"),
    (dict(subtasks=("pick_apple",), runs=0), "runs"),
    (dict(subtasks=("pick_apple",), episodes=0), "episodes"),
    (dict(subtasks=("pick_apple",), suite="habitat"), "suite"),
    (dict(subtasks=("pick_apple",), step_limits={"open_drawer": 5}), "not in the protocol"),
])
def test_protocol_validation(bad, msg):
    with pytest.raises(ValueError, match=msg):
        EvalProtocol(**bad)


def test_step_limits_per_subtask():
    p = EvalProtocol(subtasks=("pick_apple", "open_drawer"), episodes=1, runs=1, max_steps=200,
                     step_limits={"open_drawer": 120})
    assert {s.subtask: s.max_steps for s in p.episode_specs()} == {"pick_apple": 200, "open_drawer": 120}
    assert EvalProtocol.from_dict(p.to_dict()) == p


def test_population_std_matches_paper_convention():
    # Table 1: Open Fridge 99.3 +- 0.5 = runs of 99, 99, 100 (ddof = 0); ddof = 1 would give 0.58
    s = mean_std([99.0, 99.0, 100.0])
    assert round(s.mean, 1) == 99.3 and round(s.std, 1) == 0.5
    assert math.isnan(mean_std([]).mean)


def test_success_stats_per_subtask_and_mean():
    p = EvalProtocol(subtasks=("pick_apple", "open_drawer"), episodes=10, runs=3)
    counts = {("pick_apple", 0): 4, ("pick_apple", 1): 5, ("pick_apple", 2): 6,
              ("open_drawer", 0): 10, ("open_drawer", 1): 9, ("open_drawer", 2): 8}
    stats = success_stats(_records(p, lambda r, st: counts[(st, r)]), p)
    end = stats["success_at_end"]
    assert end["subtasks"]["pick_apple"].runs == [40.0, 50.0, 60.0]
    assert end["subtasks"]["pick_apple"].mean == pytest.approx(50.0)
    assert end["subtasks"]["pick_apple"].std == pytest.approx((200 / 3) ** 0.5)
    assert end["subtasks"]["open_drawer"].mean == pytest.approx(90.0)
    assert end["mean"].mean == pytest.approx(70.0)
    assert end["mean"].runs == pytest.approx([70.0, 70.0, 70.0])
    assert end["mean"].std == pytest.approx(0.0)
    once = stats["success_once"]["subtasks"]["pick_apple"]
    assert once.runs == [50.0, 60.0, 70.0]  # one more episode per run succeeded once


def test_success_stats_refuse_double_counted_or_missing_episodes():
    p = EvalProtocol(subtasks=("pick_apple",), episodes=3, runs=2)
    recs = _records(p, lambda r, st: 1)
    with pytest.raises(ValueError, match="counted twice"):
        success_stats(recs + [recs[0]], p)
    with pytest.raises(ValueError, match="2 episode records, protocol says 3"):
        success_stats(recs[1:], p)
    with pytest.raises(ValueError, match="outside the protocol"):
        success_stats(recs + [dict(recs[0], subtask="open_drawer")], p)
