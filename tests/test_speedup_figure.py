"""The speed-up figure (issue 11 item 6): one definition (table1.speedup), one rendering
(table1.speedup_text) with the MC rows it rests on, and every printer (Table 1 text and Markdown,
the bench's goals, the demo summary, the compare report's JSON) reporting it the same way. No
timing assertions: the rows' times are given."""
import json

import pytest

from sls_uq_monitor import bench, demo, table1
from sls_uq_monitor.scenario import load_scenario


def _row(method, n, w1, ms):
    r = table1.Row(method, n, deterministic=method != "mc")
    r.w1, r.runtime_s = [w1], [ms / 1e3]
    return r


QUICK = [_row("mc", m, 0.05 / m ** 0.5, m / 100) for m in table1.SAMPLES]
BENCH = QUICK + [_row("mc", 10**6, 0.05 / 1e3, 10**4)]


def test_the_figure_names_the_mc_rows_it_rests_on():
    exact = _row("exact", None, 1e-9, 2.0)
    quick, full = table1.speedup(QUICK, exact), table1.speedup(BENCH, exact)
    assert quick["bound"] == full["bound"] == "lower"      # no MC row is as accurate
    assert quick["mc_samples_max"] == 32000 and full["mc_samples_max"] == 10**6
    assert quick["ratio"] == pytest.approx(160.0) and full["ratio"] == pytest.approx(5000.0)
    assert table1.speedup_text(quick) == ">= 160x over MC m = 256..32,000"
    assert table1.speedup_text(full) == ">= 5000x over MC m = 256..1,000,000"
    assert table1.speedup_text(full, unicode=True) == "≥ 5000× over MC m = 256 … 10⁶"
    assert table1.speedup_text(full, rule=True).endswith(f"({full['rule']})")
    between = table1.speedup(QUICK, _row("exact", None, 0.05 / 3000 ** 0.5, 1.0))
    assert between["bound"] == "equal" and table1.speedup_text(between) == "30.0x over MC m = 256..32,000"
    # the JSON form (what compare writes and the demo reads back) renders the same
    assert table1.speedup_text(json.loads(json.dumps(full))) == table1.speedup_text(full)


@pytest.fixture(scope="module")
def small_table():
    """A real (small) Table 1: ground truth, exact, ttr N=4, MC m=256 and 512."""
    return table1.build(load_scenario("paper-gaussian"), repeats=1, sizes=(4,), samples=(256, 512),
                        truth_samples=20_000)


def test_every_printer_reports_the_same_figure(small_table):
    tab = small_table
    s = tab.speedups["exact"]
    want = table1.speedup_text(s)
    assert want.endswith("over MC m = 256..512")
    assert f"speed-up exact: {want} (" in table1.text(tab)
    assert f"**{table1.speedup_text(s, unicode=True)}**" in table1.markdown(tab)
    g = bench.goals(tab)["speedup_vs_mc_at_equal_w1"]
    assert g["text"] == want and g["mc_samples_max"] == 512
    d = tab.to_dict()["speedups"]["exact"]                # as the compare report stores it
    row = {"scenario": "paper-gaussian", "ticks": 200, "final_power_w": 1.0, "last_error_std_c": 0.5,
           "last_power_std_w": 0.06, "exact_w1_c": 0.0, "exact_ms": s["reference_ms"], "truth_vs_mc_w1_c": 1e-3,
           "coverage90_error": 0.9, "coverage90_power": 0.9, "report": "r.md",
           "speedup_text": table1.speedup_text(d)}
    assert want in demo.summary_text([row], True).splitlines()[2]
