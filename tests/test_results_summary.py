"""docs/results_summary.json, the machine-readable results table: the keys and shapes it promises,
and every entry traceable to a committed results JSON that holds the same numbers."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = json.loads((ROOT / "docs" / "results_summary.json").read_text())
sys.path.insert(0, str(ROOT / "experiments"))

from record import headline, load  # noqa: E402
from results import preset_overrides, summary_entry  # noqa: E402


@pytest.mark.parametrize("name", ["onestep_n0", "onestep_n5", "multistep"])
def test_each_row_holds_one_number_per_evaluation_set_from_its_source(name):
    entry = SUMMARY[name]
    sets = entry["eval_seeds"]
    assert len(sets) >= 3 and len(entry["training_seeds"]) >= 3
    shape = (len(sets), 6) if name == "multistep" else (len(sets),)
    for key in ("agent_mean_miss", "best_launch_mean_miss"):
        values = np.asarray(entry[key])
        assert values.shape == shape and np.all(np.isfinite(values)) and np.all(values >= 0)
    source = load(ROOT / entry["source"])
    scored = source["sets"] if entry.get("scores") == "policy" else headline(source)
    assert [s["eval_seed"] for s in scored] == sets and source["versions"]["commit"] == entry["commit"]
    pick = (lambda v: v) if name == "multistep" else (lambda v: v[-1])
    np.testing.assert_allclose([pick(s["agent_mean_miss"]) for s in scored], entry["agent_mean_miss"])
    assert source["config"]["history"] == {"onestep_n0": 0, "onestep_n5": 5, "multistep": 5}[name]


@pytest.mark.parametrize("name", sorted(SUMMARY))
def test_each_row_is_what_from_json_makes_of_its_committed_source_today(name):
    """``results.py --from-json`` reads the source, written before the record, into the record
    (``record.load``) and summarizes it into this very row. The preset and its overrides are left
    out: they are read against today's presets, which the test below holds for the headline rows."""
    entry = SUMMARY[name]
    got = summary_entry(load(ROOT / entry["source"]), entry["source"], entry.get("scores"))
    assert set(got) == set(entry)
    assert {k: v for k, v in got.items() if k not in ("preset", "overrides")} == {
        k: v for k, v in entry.items() if k not in ("preset", "overrides")
    }


@pytest.mark.parametrize("name", ["onestep_n0", "onestep_n5", "multistep"])
def test_the_headline_rows_ran_the_defaults(name):
    """The three headline rows are what a user gets with no overrides beyond the history: their
    sources' recorded configs equal a preset's but for ``RUN_KEYS``, read from the configs themselves."""
    entry = SUMMARY[name]
    assert entry["overrides"] == [] and entry["preset"] in ("fast", "cpu")
    source = json.loads((ROOT / entry["source"]).read_text())
    assert preset_overrides(source["config"]) == (entry["preset"], [])


def test_a_changed_setting_is_an_override_and_the_history_is_not():
    from ppt.config import override, preset, to_dict

    changed = to_dict(override(preset("fast", "onestep"), ["history=0", "relabel=0.5", "sac.hidden=(64, 64)"]))
    assert preset_overrides(changed) == ("fast", ["relabel=0.5", "sac.hidden=[64, 64]"])
    assert preset_overrides(to_dict(preset("paper", "multistep"))) == ("paper", [])


def test_a_row_scores_the_policy_or_a_named_evaluation_and_refuses_another():
    """``--scores``: ``policy`` is the run's own planner (the record's sets, no changes); an
    evaluation's name scores that evaluation; any other name is a one-line error."""
    source = load(ROOT / SUMMARY["multistep"]["source"])
    name = next(iter(source["evaluations"]))
    policy, named = summary_entry(source, None, "policy"), summary_entry(source, None, name)
    assert policy["evaluation"] == {} and named["evaluation"] == source["evaluations"][name]["changes"]
    assert policy["agent_mean_miss"] == [s["agent_mean_miss"] for s in source["sets"]]
    assert named["agent_mean_miss"] != policy["agent_mean_miss"]
    with pytest.raises(ValueError, match="--scores elsewhere: the record evaluated"):
        summary_entry(source, None, "elsewhere")
