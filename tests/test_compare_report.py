"""`sls-uq compare --quick` on the committed example bag (bags/example: 200 ticks of the whole graph,
separate processes, with the monitor's topics): Table 1 with every row, MC rows following
sampling theory, figures as valid PNGs referenced by report/index.md, --json parses, ground-truth
cross-check, the recorded monitor distributions reproduced, live coverage. No timing assertions."""
import contextlib
import io
import json
import math
import shutil
from pathlib import Path

import pytest

from sls_uq_monitor import cli, table1

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


EXAMPLE_BAG = Path(__file__).resolve().parents[1] / "bags" / "example"


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    bag = tmp_path_factory.mktemp("compare") / "example"
    shutil.copytree(EXAMPLE_BAG, bag, ignore=shutil.ignore_patterns("report"))  # the report goes to tmp
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["compare", str(bag), "--quick", "--json", "--no-progress"])
    assert code == 0
    return bag, json.loads(out.getvalue())


def test_json_has_the_whole_table(compared):
    _, rep = compared
    labels = [r["label"] for r in rep["table1"]["rows"]]
    expected = (["exact"] + [f"ttr N={n}" for n in table1.SIZES] + [f"ttr-tracked N={n}" for n in table1.SIZES]
                + [f"mc m={m}" for m in table1.SAMPLES])
    assert labels == expected
    for r in rep["table1"]["rows"]:
        assert r["repeats"] == 3
        assert math.isfinite(r["w1_mean"]) and r["w1_mean"] >= 0
        assert r["runtime_ms_mean"] > 0
        if r["method"] != "mc":
            assert r["w1_std"] == 0.0 and r["w1_std_is_zero_by_determinism"]
    paper = {r["label"]: r["paper"] for r in rep["table1"]["rows"]}
    assert paper["ttr N=32"]["w1_mean"] == 0.0058 and paper["mc m=16000"]["runtime_ms_mean"] == 554.747
    assert "exact" in rep["table1"]["speedups"] and rep["table1"]["speedups"]["exact"]["ratio"] > 0
    assert rep["table1"]["protocol"].startswith("Ground truth")
    assert rep["run"]["ticks"] == 200 and rep["noise"] == "gaussian"


def test_mc_rows_follow_sampling_theory(compared):
    _, rep = compared
    sigma = rep["table1"]["ground_truth"]["error_std"]
    ratios = [r["w1_mean"] / (1.29 * sigma / math.sqrt(r["n"])) for r in rep["table1"]["rows"] if r["method"] == "mc"]
    assert len(ratios) == len(table1.SAMPLES)
    mean_ratio = sum(ratios) / len(ratios)
    assert 1 / 1.5 <= mean_ratio <= 1.5, ratios
    assert all(0.25 <= q <= 3.0 for q in ratios), ratios


def test_ground_truth_cross_check_and_per_tick(compared):
    _, rep = compared
    g = rep["table1"]["ground_truth"]
    assert g["agrees"], g
    assert g["w1_error_vs_mc"] <= 2 * g["expected_error_mc_w1"]
    pt = rep["per_tick_w1"]
    assert len(pt["error"]) == len(pt["power"]) == 200
    # the monitor's method vs MC: within a few times the MC's own sampling error at every tick
    assert pt["summary"]["error_max_ratio_to_expected"] < 4
    assert pt["summary"]["power_max_ratio_to_expected"] < 4
    for q in ("error", "power"):
        c = rep["coverage"][q]
        assert c["ticks"] == 200
        assert 0.0 <= c["0.5"] <= c["0.9"] <= c["0.99"] <= 1.0


def test_figures_are_pngs_referenced_by_the_report(compared):
    bag, rep = compared
    report_dir = bag / "report"
    index = (report_dir / "index.md").read_text()
    assert rep["report"] == str(report_dir / "index.md")
    needed = {"error_history", "statistics_error", "statistics_power", "evolution_heatmap", "evolution_3d",
              "accuracy_runtime", "steady_state_histograms", "live_vs_offline", "per_tick_w1"}
    assert needed <= set(rep["figures"])
    for rel in rep["figures"].values():
        path = report_dir / rel
        data = path.read_bytes()
        assert len(data) > 10_000 and data[:8] == PNG_SIGNATURE, path
        assert f"]({rel})" in index
    assert "## Table 1" in index and "| exact |" in index and "Protocol" in index
    assert "CPU" in index
    assert json.loads((report_dir / "report.json").read_text())["table1"]["rows"]


def test_recorded_monitor_distributions_are_reproduced_offline(compared):
    _, rep = compared
    mon = rep["monitor"]
    assert mon["present"]
    for name in ("error", "power"):
        m = mon[name]
        assert m["decoded"] and m["messages"] == m["ticks_matched"] == 200 and m["undecoded"] == 0
        # the online twin and the offline analysis are the same computation: equal to rounding
        assert m["max_abs_mean_diff"] < 1e-9 and m["max_abs_std_diff"] < 1e-9 and m["max_abs_quantile_diff"] < 1e-9
