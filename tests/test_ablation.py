"""`mixline ablation` at smoke size: every run, the plot, the table; CI helper."""
from __future__ import annotations

import pytest

from mixline.cli import main
from mixline.report.ablation import mean_ci

pytestmark = pytest.mark.timeout(600)


def test_mean_ci_uses_student_t_for_few_seeds():
    m, lo, hi = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and hi - m == pytest.approx(4.303 * 1.0 / 3**0.5)
    assert mean_ci([5.0]) == (5.0, 5.0, 5.0)


def test_smoke_ablation_trains_every_cell_and_reports(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = ["ablation", "--tasks", "ant,coffee/grasp_lift", "--algos", "ppo,ppo_cql", "--seeds", "2", "--preset",
            "smoke", "--out", str(tmp_path / "abl"), "--set", "run.num_envs=2", "--set", "run.max_iterations=3",
            "--set", "ppo.horizon=4"]
    assert main(args) == 0
    md = capsys.readouterr().out
    for task in ("locomotion/ant", "coffee/grasp_lift"):
        for algo in ("ppo", "ppo_cql"):
            assert f"| {task} | {algo} | 2 |" in md
            for s in (0, 1):
                assert (tmp_path / "abl" / task.replace("/", "_") / algo / f"s{s}" / "done.json").is_file()
    assert (tmp_path / "abl" / "ablation.png").stat().st_size > 10_000
    assert main(args) == 0  # everything cached: no run again
    assert "[ablation]" not in capsys.readouterr().err
