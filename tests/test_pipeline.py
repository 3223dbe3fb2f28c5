"""`mixline run --preset smoke`: the whole recipe end to end, every artifact, and resuming."""
from __future__ import annotations

import json

import pytest

from mixline.cli import main

pytestmark = pytest.mark.timeout(600)


def test_smoke_run_produces_every_artifact_and_resumes(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    assert main(["run", "--preset", "smoke", "--out", str(out)]) == 0
    first = capsys.readouterr()
    steps = json.loads(first.out.strip().splitlines()[-1])["steps"]
    expected = {"1_train_grasp_lift", "1_bank_for_insert", "2_train_insert", "2_bank_for_stir", "3_train_stir",
                "4_collect", "5_offline_cql", "5_offline_bc", "6_train_ppo_full", "7_eval_cql", "7_eval_bc",
                "7_eval_ppo_full", "7_eval_chain", "8_video"}
    assert set(steps) == expected
    for name in ("report.md", "curves_grasp_lift.png", "curves_insert.png", "curves_stir.png", "cql_losses.png",
                 "banks/insert_start.npz", "banks/stir_start.npz", "dataset/data/main_data.hdf5",
                 "offline/cql/policy.pt", "offline/bc/policy.pt", "train/stir/policy.pt"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    for part in ("(a)", "(b)", "(c)", "(d)", "CQL on the collected dataset", "cql_losses.png"):
        assert part in report, part
    for name in ("7_eval_cql", "7_eval_chain", "7_eval_ppo_full"):
        r = json.loads((out / "steps" / f"{name}.json").read_text())
        assert r["episodes"] == 8 and set(r["stage_success"]) == {"grasp_lift", "insert", "stir"}
    budget = json.loads((out / "steps" / "6_train_ppo_full.json").read_text())
    assert budget["env_steps"] >= budget["env_step_budget"]  # same env-step budget as the three stages
    # An interrupted run: the stir stage's result and the evaluations are gone, its checkpoint stays.
    for name in ("3_train_stir", "7_eval_cql"):
        (out / "steps" / f"{name}.json").unlink()
    (out / "report.md").unlink()
    assert main(["run", "--preset", "smoke", "--out", str(out)]) == 0
    again = capsys.readouterr().err
    assert "[1_train_grasp_lift] done earlier (cached)" in again and "[4_collect] done earlier (cached)" in again
    assert "[3_train_stir] ..." in again and "[7_eval_cql] ..." in again
    assert (out / "report.md").is_file()
