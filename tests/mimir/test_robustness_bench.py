"""`mimir bench robustness`: the shipped policy on varied rigs, on tiny settings."""

import json

from mimir.bench.robustness import ALL_DRAWN, NOMINAL, conditions
from mimir.cli import main
from sim.variation import WIDE


def test_the_conditions_are_the_nominal_rig_each_factor_at_each_end_and_all_drawn():
    names = [name for name, _ in conditions(WIDE)]
    assert names[0] == NOMINAL and names[-1] == ALL_DRAWN and len(names) == len(set(names)) == 21
    assert dict(conditions(WIDE))[ALL_DRAWN] is None  # drawn per episode by the env


def test_bench_robustness_runs_every_condition_and_writes_its_figures(tmp_path, capsys):
    path = tmp_path / "robustness.json"
    assert main(["bench", "robustness", "--episodes", "1", "--workers", "1", "--json", str(path),
                 "--png", str(tmp_path / "r.png")]) == 0
    figures = json.loads(path.read_text())
    assert list(figures["conditions"]) == [name for name, _ in conditions(WIDE)]
    for m in figures["conditions"].values():
        assert m["episodes"] == 1 and 0.0 <= m["ci95"][0] <= m["success_rate"] <= m["ci95"][1] <= 1.0
        assert m["min_clearance_m"] > 0 and m["interventions_per_episode"] >= 0
    assert (tmp_path / "r.png").stat().st_size > 0 and "all drawn together" in capsys.readouterr().out
