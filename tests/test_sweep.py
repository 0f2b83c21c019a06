"""The sweep's seed axis sharded over 4 forced CPU devices (a child process) gives the per-seed results of
1 device (conftest's in-process sweep)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from sweep import device_count  # noqa: E402


def test_seeds_that_do_not_divide_the_devices_are_warned_of():
    assert device_count(4, 4) == (4, None) and device_count(4, 8, 2) == (2, None)
    count, warning = device_count(6, 4)
    assert count == 3 and "6 seeds do not divide over 4 devices: using 3" in warning


def _sweep(out: Path, devices: int) -> None:
    cache = Path(os.environ.get("JAX_COMPILATION_CACHE_DIR", ROOT / ".cache" / "jax")).resolve()
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4",
           "JAX_COMPILATION_CACHE_DIR": str(cache)}  # fmt: skip
    # The override right after --seeds: overrides may come anywhere.
    cmd = [sys.executable, str(ROOT / "experiments" / "sweep.py"), "--preset", "tiny", "--seeds", "0", "1", "2", "3",
           "episodes=8", "--devices", str(devices), "--out", str(out), "--no-progress"]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
@pytest.mark.xdist_group("tiny_sweep")
def test_sharded_sweep_matches_one_device(tiny_sweep, tmp_path):
    # The one-device reference is conftest's in-process sweep of the same seeds and config.
    _sweep(tmp_path / "four", 4)
    one, four = (json.loads((d / "aggregate.json").read_text()) for d in (tiny_sweep, tmp_path / "four"))
    assert len(one["devices"]) == 1 and len(four["devices"]) == 4
    assert (tmp_path / "four" / "checkpoint").is_dir()  # the sharded train states, saved
    assert (tmp_path / "four" / "seed_3" / "figures" / "learning_curve.png").exists()
    assert list((tmp_path / "four" / "seed_3" / "tensorboard").iterdir())
    for seed in range(4):
        a = (tiny_sweep / f"seed_{seed}" / "metrics.csv").read_text().splitlines()
        b = (tmp_path / "four" / f"seed_{seed}" / "metrics.csv").read_text().splitlines()
        assert a[0] == b[0]
        rows_a = np.array([[float(v) for v in r.split(",")] for r in a[1:]])
        rows_b = np.array([[float(v) for v in r.split(",")] for r in b[1:]])
        # Same program, other batch shapes per device: float32 rounding differs slightly, no more.
        np.testing.assert_allclose(rows_a, rows_b, rtol=2e-4, atol=1e-5, equal_nan=True)
    means = [four["per_throw"][t]["seed_means"] for t in four["per_throw"]]
    np.testing.assert_allclose(means, [one["per_throw"][t]["seed_means"] for t in one["per_throw"]], rtol=2e-4)
