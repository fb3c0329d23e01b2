"""More than one device (soijax.distributed): helpers here, sharded-vs-single-device in a subprocess.

The test process has one CPU device; ``tests/multidevice_check.py`` runs with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` and compares, on the same seeds,
each sharded path with its single-device path. Tolerances: generation bit-identical;
training losses and parameters within 1e-6 (float32 summation order of the
per-device partial sums); planning (fixed-step L-BFGS) actions within 1e-6 m (in
practice identical), costs within 1e-6 relative. (With a backtracking line search a
last-bit difference can flip an accepted step: actions then agree to ~1e-3 m,
costs to ~1e-4 relative, measured.)
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import distributed as dist

SCRIPT = Path(__file__).with_name("multidevice_check.py")


def test_one_device_mesh_and_helpers():
    assert dist.device_count(0) == len(jax.devices()) == 1
    mesh = dist.make_mesh()
    assert mesh.size == 1 and mesh.axis_names == ("data",)
    x = {"a": np.arange(10.0).reshape(5, 2), "b": jnp.arange(5)}
    padded, n = dist.pad_batch(x, 4)
    assert n == 5 and padded["a"].shape == (8, 2) and padded["b"].shape == (8,)
    np.testing.assert_array_equal(padded["a"][5:], np.repeat(x["a"][-1:], 3, axis=0))
    np.testing.assert_array_equal(dist.unpad(padded, n)["a"], x["a"])
    assert dist.pad_batch(x, 5)[0] is x
    s = dist.shard_batch(padded, mesh)
    assert s["a"].sharding == dist.batch_sharding(mesh)
    r = dist.replicate({"w": np.ones(3)}, mesh)
    assert r["w"].sharding.is_fully_replicated
    np.testing.assert_array_equal(dist.to_host(s)["a"], padded["a"])
    assert dist.padded_size(5, 4) == 8 and dist.padded_size(8, 4) == 8
    assert dist.is_main_process()
    dist.barrier("noop")  # one process: returns at once


def test_bad_device_counts():
    with pytest.raises(ValueError, match="only 1"):
        dist.make_mesh(2)
    with pytest.raises(ValueError, match="0 \\(all\\) or positive"):
        dist.resolve_devices(-1)
    with pytest.raises(ValueError, match="multiple"):
        dist.shard_batch(np.zeros(3), _fake_mesh_of(2))
    with pytest.raises(ValueError, match="disagree"):
        dist.pad_batch((np.zeros(2), np.zeros(3)), 2)


def _fake_mesh_of(n):
    class M:  # only .size is read before the check fires
        size = n

    return M()


def test_initialize_without_coordinator_is_a_no_op(monkeypatch):
    for k in (dist.ENV_COORDINATOR, "JAX_COORDINATOR_ADDRESS"):
        monkeypatch.delenv(k, raising=False)
    assert dist.initialize() is False
    assert jax.process_count() == 1


def test_train_config_devices_default_and_cli():
    from soijax.cli import build_parser
    from soijax.config import from_options
    from soijax.models import TrainConfig

    assert TrainConfig().devices == 0  # all devices; one here, so the single-device step
    args = build_parser().parse_args(["train", "data", "--train.devices", "2"])
    assert from_options(args, "train", TrainConfig()).devices == 2
    args = build_parser().parse_args(["generate", "out", "--devices", "1"])
    assert args.devices == 1


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    out = tmp_path_factory.mktemp("md") / "result.json"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=SCRIPT.parent.parent,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["devices"] == 4
    return result


def test_generation_sharded_equals_single_device(four_devices):
    g = four_devices["generate"]
    assert g["devices"] == 4 and g["one_devices"] is None  # meta.json records the sharded run's devices
    assert g["equal"], g["max_abs"]  # bit-identical arrays, padding included


def test_training_sharded_equals_single_device(four_devices):
    t = four_devices["train"]
    assert t["n_devices"] == 4
    np.testing.assert_allclose(t["train_loss"][1], t["train_loss"][0], rtol=1e-6)
    np.testing.assert_allclose(t["val_loss"][1], t["val_loss"][0], rtol=1e-6)
    np.testing.assert_allclose(t["eval_loss"][1], t["eval_loss"][0], rtol=1e-6)
    assert t["params_max_abs"] < 1e-6


def test_planning_sharded_equals_single_device(four_devices):
    p = four_devices["plan"]
    assert p["n_devices"] == 4 and p["shape"] == [6, 2, 8] and p["traces"] == 1  # padding stripped
    for ref in ("vs_full_batch", "vs_same_share"):
        assert p[ref]["actions"] < 1e-6 and p[ref]["grippers"] < 1e-6, p[ref]
        assert p[ref]["shooting_cost"] < 1e-7 and p[ref]["converged"] == 0.0, p[ref]  # costs are ~5e-3
    assert p["rel_cost_vs_full_batch"] < 1e-6


@pytest.mark.skipif(
    os.environ.get("SOIJAX_TEST_MULTIHOST") != "1",
    reason="two processes × 2 CPU devices through jax.distributed: set SOIJAX_TEST_MULTIHOST=1",
)
def test_two_processes_match_one_device(tmp_path):
    script = SCRIPT.with_name("multihost_check.py")
    proc = subprocess.run(
        [sys.executable, str(script), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=SCRIPT.parent.parent,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    got = json.loads((tmp_path / "multihost.json").read_text())
    assert (got["processes"], got["devices"], got["local_devices"]) == (2, 4, 2)
    ref = got["reference"]
    np.testing.assert_allclose(got["val"], ref["val"], rtol=1e-6)
    for a, b in zip(got["params"], ref["params"]):
        np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(got["actions"], ref["actions"], atol=1e-6)
