"""One driver per run folder: a second training run into a folder another live driver is writing is refused
(two jobs on one --out interleaved their metrics and one died inside Ray Train); a lease whose driver is gone is
taken over, at once when it ran on this host, after LEASE_STALE_S otherwise."""
import json
import subprocess
import sys

import pytest

from jobs.cli import main as cli
from training.run_folder import LEASE, RunLease


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def _lease(run, clock, **kw):
    return RunLease(str(run), clock=clock, sleep=clock.sleep, **kw)


def test_a_live_holder_refuses_a_second_driver(tmp_path):
    clock = Clock()
    first = _lease(tmp_path, clock, beat_s=1000.0)  # its beat thread stays quiet: the test beats by hand
    first.acquire()
    second = _lease(tmp_path, clock, beat_s=30.0, stale_s=60.0)
    orig_sleep = clock.sleep

    def sleep_and_beat(s):  # while the second one waits, the first holder is alive and beats
        orig_sleep(s)
        first._write()
    second.sleep = sleep_and_beat
    with pytest.raises(FileExistsError, match=r"another training run \(pid \d+ on .*\) is writing this run folder"):
        second.acquire()
    first.release()
    assert not (tmp_path / LEASE).exists()
    _lease(tmp_path, Clock()).acquire().release()  # free again


def test_a_lease_of_a_killed_local_driver_is_taken_over_at_once(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()  # a pid that is gone
    import socket

    (tmp_path / LEASE).write_text(json.dumps({"host": socket.gethostname(), "pid": p.pid, "token": "dead",
                                              "heartbeat": 1000.0}))
    clock = Clock()
    lease = _lease(tmp_path, clock).acquire()
    assert clock.t == 1000.0  # no waiting
    assert json.loads((tmp_path / LEASE).read_text())["token"] == lease.me["token"]
    lease.release()


def test_a_lease_from_another_host_that_stopped_beating_goes_stale(tmp_path):
    (tmp_path / LEASE).write_text(json.dumps({"host": "gone-node", "pid": 1, "token": "old", "heartbeat": 1000.0}))
    clock = Clock()
    lease = _lease(tmp_path, clock, beat_s=15.0, stale_s=60.0).acquire()
    assert 60.0 < clock.t - 1000.0 <= 75.0  # waited until the lease was older than stale_s, then took it
    lease.release()


def test_train_into_a_folder_held_by_a_live_driver_is_one_line(train_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    holder = RunLease(str(run), beat_s=0.2, stale_s=1.0).acquire()  # this process, alive, beating
    try:
        rc = cli(["train", "--data", train_dataset, "--out", str(run), "--config", "debug", "--max-steps", "1",
                  "--set", "data.global_batch=2", "--set", "data.micro_batch=2"])
    finally:
        holder.release()
    err = capsys.readouterr().err
    assert rc == 2 and "is writing this run folder now" in err
    assert not (run / "config.json").exists()  # the refused run wrote nothing


def test_an_empty_lease_file_goes_stale_by_its_age_instead_of_spinning(tmp_path):
    """A holder killed between creating the file and writing it leaves it empty: it reads as a holder that beat
    at the file's mtime (it spun forever: the exclusive create kept failing)."""
    import os

    (tmp_path / LEASE).write_text("")
    os.utime(tmp_path / LEASE, (1000.0, 1000.0))
    clock = Clock()
    lease = _lease(tmp_path, clock, beat_s=15.0, stale_s=60.0).acquire()
    assert 60.0 < clock.t - 1000.0 <= 75.0
    assert json.loads((tmp_path / LEASE).read_text())["token"] == lease.me["token"]
    lease.release()
    assert not (tmp_path / LEASE).exists() and not list(tmp_path.glob("*.tmp"))
