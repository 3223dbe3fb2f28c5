"""`mixline bench env`: a tiny run through the CLI, and its argument errors."""
from __future__ import annotations

import json

import pytest

from mixline.cli import main

pytestmark = pytest.mark.timeout(120)

FIELDS = ("task", "num_envs", "threads", "substeps", "timestep", "machine", "env_steps_per_s",
          "raw_steps_per_s", "ratio_env_over_raw", "speedup_env", "speedup_raw", "repeats", "seconds")


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT


def test_bench_env_tiny_json(tmp_path, capsys):
    out = tmp_path / "sub" / "bench.json"
    rc = main(["bench", "env", "--task", "coffee/grasp_lift", "--num-envs", "4", "--threads", "2",
               "--seconds", "0.3", "--repeats", "1", "--warmup", "1", "--json", "--out", str(out)])
    assert rc == 0
    stdout = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert json.loads(stdout) == res  # --json prints the same object it writes

    for key in FIELDS:
        assert key in res, key
    assert res["task"] == "coffee/grasp_lift"
    assert (res["num_envs"], res["threads"], res["repeats"], res["seconds"]) == (4, 2, 1, 0.3)
    assert res["substeps"] >= 1 and res["timestep"] > 0
    for key in ("platform", "cpu_model", "nproc", "mujoco", "torch"):
        assert key in res["machine"], key

    for table in ("env_steps_per_s", "raw_steps_per_s", "ratio_env_over_raw", "speedup_env", "speedup_raw"):
        assert set(res[table]) == {"1", "2"}, table
        assert all(v > 0 for v in res[table].values()), table
    for t in ("1", "2"):
        env, raw = res["env_steps_per_s"][t], res["raw_steps_per_s"][t]
        assert res["ratio_env_over_raw"][t] == pytest.approx(env / raw, rel=1e-12)
        assert res["raw_mj_steps_per_s"][t] == pytest.approx(raw * res["substeps"], rel=1e-12)
        assert res["speedup_env"][t] == pytest.approx(env / res["env_steps_per_s"]["1"], rel=1e-12)
        assert res["speedup_raw"][t] == pytest.approx(raw / res["raw_steps_per_s"]["1"], rel=1e-12)
        assert res["speedup_env_over_raw"][t] == pytest.approx(
            res["ratio_env_over_raw"][t] / res["ratio_env_over_raw"]["1"], rel=1e-9)
    assert res["speedup_env"]["1"] == res["speedup_raw"]["1"] == 1.0
    assert {"ratio_env_over_raw", "speedup_env_over_raw", "at_issue_config"} <= set(res["bars"])
    assert res["bars"]["speedup_env_over_raw"]["value"] == res["speedup_env_over_raw"]["2"]
    assert res["bars"]["at_issue_config"] is False  # the bars are defined at 64 envs


def test_bench_env_table_single_thread(capsys):
    rc = main(["bench", "env", "--num-envs", "2", "--threads", "1", "--seconds", "0.1", "--repeats", "1",
               "--warmup", "0", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "env/raw" in out and "bars: not evaluated" in out


@pytest.mark.parametrize("args, needle", [
    (["--num-envs", "0"], "--num-envs"),
    (["--threads", "0"], "--threads"),
    (["--num-envs", "2", "--threads", "4"], "--threads"),
    (["--seconds", "0"], "--seconds"),
    (["--repeats", "0"], "--repeats"),
    (["--slice", "-1"], "--slice"),
    (["--task", "coffee/grasp_lfit"], "unknown task"),
])
def test_bench_env_bad_arguments(args, needle, capsys, tmp_path):
    out = tmp_path / "never.json"
    rc = main(["bench", "env", "--seconds", "0.1", *args, "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("mixline bench: error: ") and needle in err
    assert not out.exists()


def test_bench_cql_reports_updates_and_flops(capsys):
    assert main(["bench", "cql", "--preset", "smoke", "--threads", "1", "--seconds", "0.2", "--repeats", "1",
                 "--warmup", "1", "--json", "--quiet"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["batch_size"] == 64 and r["num_critics"] == 2 and set(r["results"]) == {"cql", "bc"}
    assert r["provenance"]["argv"][-1] == "--quiet" and "git_commit" in r["provenance"]
    cql, bc = r["results"]["cql"][0], r["results"]["bc"][0]
    assert cql["updates_per_s"] > 0 and cql["gflop_per_update"] > bc["gflop_per_update"] > 0
    # the matmul bound: the update's own matmuls (CQL makes more than BC), a fraction of its time
    assert cql["matmul_calls"] > bc["matmul_calls"] > 0
    assert 0 < cql["fraction_of_matmul_bound"] < 1.5 and cql["matmul_bound_s"] > 0


def test_bench_cql_times_a_variant_against_the_base_interleaved(capsys):
    assert main(["bench", "cql", "--preset", "smoke", "--threads", "1", "--seconds", "0.1", "--repeats", "2",
                 "--warmup", "1", "--algos", "iql", "--against", "cql.fused_optimizer=true", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["against"] == ["cql.fused_optimizer=true"] and set(r["results"]) == {"iql"}
    row = r["results"]["iql"][0]
    assert row["rounds"] == 2 and len(row["updates_per_s_all"]) == len(row["against_updates_per_s_all"]) == 2
    assert row["updates_per_s"] > 0 and row["against_updates_per_s"] > 0 and row["ratio"] > 0


def test_bench_cql_refuses_unknown_algos(capsys):
    assert main(["bench", "cql", "--algos", "sac"]) == 2
    assert "--algos takes cql, cql_bc, cql_awr, iql and/or bc" in capsys.readouterr().err


def test_matmul_bound_records_each_matmul_with_its_layout():
    import torch

    from mixline.bench.matmul_bound import MatmulBound

    a, b = torch.randn(64, 32), torch.randn(48, 32)
    bias = torch.randn(48)

    def fn():
        torch.mm(a, b.t())  # a transposed view, as a backward pass makes
        torch.addmm(bias, a, b.t())
        torch.addmm(bias, a, b.t())
        a + 1.0  # not a matmul: not counted

    bound = MatmulBound(fn)
    assert bound.num_calls == 3
    assert {(name, n) for (name, _, _), n in bound.calls.items()} == {("aten::mm", 1), ("aten::addmm", 2)}
    (shapes, strides), = [(s, st) for (name, s, st) in bound.calls if name == "aten::mm"]
    assert shapes == ((64, 32), (32, 48)) and strides[1] == (1, 32)  # b.t(): column-major
    assert bound.seconds() > 0
