import os

import pytest
import torch

from incom import threads


def test_auto_threads_takes_the_idle_cores(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    for idle, expected in [(4.0, 4), (2.6, 3), (1.4, 1), (0.2, 1), (9.0, 4), (None, 4)]:
        monkeypatch.setattr(threads, "idle_cores", lambda idle=idle: idle)
        assert threads.auto_threads() == expected


def test_an_exported_omp_num_threads_is_the_default(monkeypatch):
    monkeypatch.setattr(threads, "idle_cores", lambda: 4.0)
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    for value, expected in [("1", 1), ("3", 3), ("", 4), ("0", 4), ("two", 4)]:
        monkeypatch.setenv("OMP_NUM_THREADS", value)
        assert threads.auto_threads() == expected


def test_idle_cores_reads_proc_stat():
    idle = threads.idle_cores(0.05)
    assert idle is None or 0.0 <= idle <= os.cpu_count() + 1e-6


def test_set_threads_sets_torch_and_refuses_zero():
    before = torch.get_num_threads()
    try:
        assert threads.set_threads(1) == 1 and torch.get_num_threads() == 1
        assert 1 <= threads.set_threads(None) <= threads.usable_cores()
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        threads.set_threads(0)
