"""The metrics synchronise their state across processes: 2 CPU processes over gloo give the result of one."""

import datetime
import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from _references import random_pairs, small_rotations

from rlwg.metrics import DTRI, RotationError, TranslationError, VideoQuality

SHARDS = (slice(0, 3), slice(3, 8))  # uneven on purpose: rank 0 sees 3 items, rank 1 sees 5


def make_metrics():
    return {
        "dtri": DTRI(),
        "dtri_per_pair": DTRI(per_pair=True),
        "trans": TranslationError(return_std=True),
        "rot": RotationError(return_std=True),
        "video": VideoQuality(return_std=True),
    }


def make_data():
    d_src, d_tgt, R, t, K = random_pairs(8, seed=7)
    g = torch.Generator().manual_seed(8)
    t_cmd = torch.randn(8, 12, 3, generator=g, dtype=torch.float64)
    t_est = t_cmd + 0.3 * torch.randn(8, 12, 3, generator=g, dtype=torch.float64)
    R_cmd = small_rotations(8 * 12, 1.0, g).reshape(8, 12, 3, 3)
    R_est = small_rotations(8 * 12, 0.3, g).reshape(8, 12, 3, 3) @ R_cmd
    s_vis, s_mot = torch.rand(8, generator=g), torch.rand(8, generator=g)
    return {
        "dtri": (d_src, d_tgt, R, t, K, K),
        "dtri_per_pair": (d_src, d_tgt, R, t, K, K),
        "trans": (t_est, t_cmd),
        "rot": (R_est, R_cmd),
        "video": (s_vis, s_mot),
    }


def update_all(metrics, data, sl):
    for name, metric in metrics.items():
        metric.update(*(x[sl] for x in data[name]))


def compute_all(metrics):
    return {name: metric.compute() for name, metric in metrics.items()}


def worker(rank, world_size, port, out_path):
    dist.init_process_group(
        "gloo",
        init_method=f"tcp://127.0.0.1:{port}",
        rank=rank,
        world_size=world_size,
        timeout=datetime.timedelta(seconds=60),
    )
    try:
        metrics = make_metrics()
        update_all(metrics, make_data(), SHARDS[rank])
        results = compute_all(metrics)
        if rank == 0:
            torch.save(results, out_path)
    finally:
        dist.destroy_process_group()


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.distributed
@pytest.mark.timeout(180)
def test_two_process_gloo_matches_one_process(tmp_path, monkeypatch):
    # The children need no compiled kernels: the reference ops give identical counts and angles.
    monkeypatch.setenv("RLWG_DISABLE_EXT", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out_path = os.fspath(tmp_path / "rank0.pt")
    mp.spawn(worker, args=(2, free_port(), out_path), nprocs=2, join=True)
    synced = torch.load(out_path)

    single = make_metrics()
    update_all(single, make_data(), slice(0, 8))
    expected = compute_all(single)
    assert set(synced) == set(expected)
    for name in expected:
        torch.testing.assert_close(synced[name], expected[name], msg=f"{name} differs after DDP sync")
