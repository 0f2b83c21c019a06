"""The parameter-range search's one program on the tiny preset: a row per design beside its best
launch, the agent axis is the design axis, and a lane trains as its design's agent trained alone.
Two designs throughout, so the three tests share one compiled program (the compilation cache)."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import param_search  # noqa: E402

from ppt.host import Clock, run_keys  # noqa: E402
from ppt.learn import learner, observation, task  # noqa: E402
from ppt.sim.model import build_fleet  # noqa: E402
from ppt.sim.plane import REPORT_WING_TIP_Z, sample_designs, vertex_index  # noqa: E402


def _fleet(config, count=2):
    return build_fleet(sample_designs(run_keys(config).train_designs, count, config.ranges))


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
@pytest.mark.xdist_group("param_search")  # the tiny program compiles once, for both tests
def test_script_writes_a_row_per_design_beside_its_best_launch(tmp_path):
    out = tmp_path / "ps.json"
    args = ["--preset", "tiny", "--designs", "2", "--iterations", "16", "--search", "cheap", "--threshold", "4",
            "--out", str(tmp_path), "--json", str(out), "--no-progress"]  # fmt: skip
    assert param_search.main(args) == 0
    result = json.loads(out.read_text())
    rows = result["per_design"]
    assert [r["design"] for r in rows] == [0, 1] and rows[0]["final_miss"] != rows[1]["final_miss"]
    for r in rows:
        misses = np.asarray([r["final_miss"], r["best_launch_miss"]])
        assert np.isfinite(misses).all() and misses.min() >= 0
        v = np.asarray(r["vertices"])  # the parameters are the row's own design's
        assert r["B z (mean)"] == pytest.approx((v[vertex_index("B"), 2] + v[vertex_index("B'"), 2]) / 2)
        assert r["learned"] == (r["final_miss"] < 4) and len(r["train_miss_by_chunk"]) == 2
    assert result["config"]["ranges"]["wing_tip_z"] == list(REPORT_WING_TIP_Z)  # the paper's ranges are searched
    summary = result["summary"]
    assert summary["learned"] == sum(r["learned"] for r in rows)
    learned_b = [r["B z (mean)"] for r in rows if r["learned"]]
    extent = pytest.approx([min(learned_b), max(learned_b)]) if learned_b else None
    assert summary["by_parameter"]["B z (mean)"]["learned"] == extent
    assert result["seconds"]["compile"] > 0 and result["seconds"]["train"] > 0
    assert result["paper_way"]["seconds"] == pytest.approx(130 * 5000 / 37)
    assert (tmp_path / "param_search.png").stat().st_size > 0


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
@pytest.mark.xdist_group("param_search")
def test_swapping_the_designs_swaps_the_agents():
    config = param_search.agent_config("tiny", 16, [])
    assert (config.designs, config.history, config.setting) == (1, 0, "onestep")
    assert observation.obs_dim(config) == task.TASK_FEATURES  # the agent sees no history
    fleet = _fleet(config)
    _, rewards, _ = param_search.train_agents(config, fleet, 0, Clock(), progress=False)
    _, swapped, _ = param_search.train_agents(config, fleet.take(jnp.array([1, 0])), 0, Clock(), progress=False)
    assert rewards.shape == (2, config.evaluation.episodes, 1) and np.isfinite(rewards).all()
    # Same key, same targets: a lane's agent is its design's, and no other lane's design reaches it.
    assert not np.allclose(rewards[0], rewards[1])
    np.testing.assert_allclose(swapped[::-1], rewards, rtol=1e-6, atol=1e-7)


@pytest.mark.smoke  # the tiny program and make_train's, compiled cold (make smoke)
def test_a_lane_trains_as_its_design_trained_alone():
    config = param_search.agent_config("tiny", 16, [])
    fleet = _fleet(config)
    states, rewards, _ = param_search.train_agents(config, fleet, 0, Clock(), progress=False)
    alone = fleet.take(jnp.array([1]))
    trainer = learner.make_train(config, alone)
    state, _ = jax.jit(trainer.train)(jax.random.PRNGKey(0), trainer.data)
    own = jax.jit(trainer.evaluate)(state, alone, run_keys(config).evaluation)
    np.testing.assert_allclose(rewards[1], np.asarray(own), rtol=1e-4, atol=1e-5)
    lane = jax.tree.map(lambda x: x[1], states.sac.actor)
    for a, b in zip(jax.tree.leaves(lane), jax.tree.leaves(state.sac.actor)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_the_winglet_table_bins_the_written_designs(tmp_path, capsys):
    rows = [  # winglet height above the tips (m), final miss, best launch
        (-0.005, 1.5, 1.4),
        (0.001, 0.2, 0.05),
        (0.003, 0.1, 0.03),
        (0.004, 0.4, 0.02),
        (0.015, 0.5, None),
    ]
    result = {"per_design": [{"C z - B z (mean)": h, "final_miss": f, "best_launch_miss": b, "learned": f < 0.3}
                             for h, f, b in rows]}  # fmt: skip
    path = tmp_path / "search.json"
    path.write_text(json.dumps(result))
    assert param_search.main(["--table", str(path), "--edges", "-10", "0", "5", "10"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[2] == "| -10 to +0 mm | 1 | 0 | 1.500 | 1.400 |"
    assert lines[3] == "| +0 to +5 mm | 3 | 2 | 0.200 | 0.030 |"
    assert lines[4] == "| all | 5 | 2 | 0.400 | nan |"  # the design above +10 mm counts only here
