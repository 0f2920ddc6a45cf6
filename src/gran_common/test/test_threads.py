"""The thread policy: argument > environment > default, errors that name the bad value."""

from __future__ import annotations

import os

import pytest
import torch

from gran_common import threads


def test_resolution_order(monkeypatch):
    monkeypatch.delenv(threads.ENV_THREADS, raising=False)
    monkeypatch.delenv(threads.ENV_TAICHI_THREADS, raising=False)
    assert threads.resolve_threads() == 1
    monkeypatch.setenv(threads.ENV_THREADS, "2")
    assert threads.resolve_threads() == 2
    assert threads.taichi_threads() == 2  # follows GRAN_THREADS
    monkeypatch.setenv(threads.ENV_TAICHI_THREADS, "3")
    assert threads.taichi_threads() == 3
    assert threads.resolve_threads(4) == 4  # the argument wins
    assert threads.resolve_threads(0) == (os.cpu_count() or 1)  # 0 = all cores


@pytest.mark.parametrize("bad", ["-1", "two", "1.5"])
def test_bad_values_are_named(monkeypatch, bad):
    monkeypatch.setenv(threads.ENV_THREADS, bad)
    with pytest.raises(ValueError, match=f"GRAN_THREADS must be an integer >= 0.*{bad}"):
        threads.resolve_threads()


def test_apply_sets_torch_blas_and_taichi(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv(threads.ENV_TAICHI_THREADS, raising=False)
    for var in threads.BLAS_VARIABLES + ("OMP_WAIT_POLICY", threads.ENV_THREADS):
        monkeypatch.setenv(var, "x")  # restored by monkeypatch afterwards
    try:
        policy = threads.apply_thread_policy(2)
        assert torch.get_num_threads() == 2
        assert policy.threads == 2 and policy.taichi_threads == 2
        assert all(os.environ[v] == "2" for v in threads.BLAS_VARIABLES)
        assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
        assert threads.taichi_threads() == 2  # later ti.init calls follow the policy
        assert threads.apply_thread_policy(1, taichi=2).taichi_threads == 2
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
