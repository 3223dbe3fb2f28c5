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
    m, lo, hi = mean_ci([1.0, 0.2, 1.0], rate=True)  # a success rate: its interval stays in [0, 1]
    assert (lo, hi) == (0.0, 1.0) and mean_ci([1.0, 0.2, 1.0])[1] < 0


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
    for label in ("success", "spoon_arm sub-goal", "cup_arm sub-goal", "return"):  # coffee: every metric
        assert f"| coffee/grasp_lift | ppo_cql | 2 | {label} " in md
    assert "| locomotion/ant | ppo | 2 | return " in md and "| locomotion/ant | ppo | 2 | success" not in md
    assert (tmp_path / "abl" / "ablation.png").stat().st_size > 10_000
    assert main(args) == 0  # everything cached: no run again
    assert "[ablation]" not in capsys.readouterr().err


def test_overrides_reach_only_their_task_and_algo():
    from mixline.workflows.ablation import run_overrides
    tasks, algos = ["locomotion/ant", "coffee/grasp_lift"], {"ppo": "ppo", "ppo_cql": "ppo_cql"}
    o = run_overrides(["run.num_envs=2"], ["coffee/grasp_lift:run.max_iterations=9"],
                      ["coffee/grasp_lift=data/expert"], tasks, algos)
    assert o["locomotion/ant", "ppo"] == o["locomotion/ant", "ppo_cql"] == ["run.num_envs=2"]
    assert o["coffee/grasp_lift", "ppo"] == ["run.num_envs=2", "run.max_iterations=9"]
    assert o["coffee/grasp_lift", "ppo_cql"] == ["run.num_envs=2", "run.max_iterations=9",
                                                 "ppo.cql_dataset=data/expert"]
    assert run_overrides([], ["ant:ppo.lr=1e-4"], [], tasks, algos)["locomotion/ant", "ppo"] == ["ppo.lr=1e-4"]


@pytest.mark.parametrize("task_sets, datasets", [(["humanoid:run.seed=1"], []), (["ant"], []),
                                                 ([], ["coffee/grasp_lift"]), ([], ["walker=x"])])
def test_overrides_for_a_task_not_ablated_or_malformed_are_refused(task_sets, datasets):
    from mixline.config import ConfigError
    from mixline.workflows.ablation import run_overrides
    with pytest.raises(ConfigError, match="must be --(task-set|dataset)"):
        run_overrides([], task_sets, datasets, ["locomotion/ant", "coffee/grasp_lift"], {"ppo": "ppo"})


def test_named_arms_get_their_own_overrides_and_the_dataset_of_their_algo():
    from mixline.workflows.ablation import parse_arms, run_overrides
    arms = parse_arms("ppo, ppo_cql,placebo=ppo_cql")
    assert arms == {"ppo": "ppo", "ppo_cql": "ppo_cql", "placebo": "ppo_cql"}
    o = run_overrides(["run.num_envs=2"], [], ["coffee/grasp_lift=data/expert"], ["coffee/grasp_lift"], arms,
                      ["placebo:ppo.cql_target=1e9"])
    assert o["coffee/grasp_lift", "ppo"] == ["run.num_envs=2"]
    assert o["coffee/grasp_lift", "ppo_cql"] == ["run.num_envs=2", "ppo.cql_dataset=data/expert"]
    assert o["coffee/grasp_lift", "placebo"] == ["run.num_envs=2", "ppo.cql_dataset=data/expert",
                                                 "ppo.cql_target=1e9"]


@pytest.mark.parametrize("spec", ["ppo,sac", "a=ppo,a=ppo_cql", "ppo,ppo", "bad name=ppo", " , "])
def test_malformed_or_repeated_arms_are_refused(spec):
    from mixline.config import ConfigError
    from mixline.workflows.ablation import parse_arms
    with pytest.raises(ConfigError, match="--algos"):
        parse_arms(spec)


@pytest.mark.parametrize("item", ["other:ppo.lr=1", "placebo", "placebo:ppo.lr"])
def test_an_arm_set_for_an_unknown_arm_or_without_a_value_is_refused(item):
    from mixline.config import ConfigError
    from mixline.workflows.ablation import run_overrides
    with pytest.raises(ConfigError, match="must be --arm-set ARM:KEY=VALUE"):
        run_overrides([], [], [], ["locomotion/ant"], {"placebo": "ppo_cql"}, [item])


def test_a_named_arm_trains_its_algo_with_its_overrides_in_its_own_folder(tmp_path, capsys):
    import json
    args = ["ablation", "--tasks", "ant", "--algos", "ppo,placebo=ppo_cql", "--arm-set", "placebo:ppo.cql_target=1e9",
            "--seeds", "1", "--preset", "smoke", "--out", str(tmp_path), "--set", "run.num_envs=2",
            "--set", "run.max_iterations=2", "--set", "ppo.horizon=4"]
    assert main(args) == 0
    assert "| locomotion/ant | placebo | 1 | return " in capsys.readouterr().out
    cfg = json.loads((tmp_path / "locomotion_ant" / "placebo" / "s0" / "config.json").read_text())["ppo"]
    assert cfg["cql"] is True and cfg["cql_target"] == 1e9
    assert json.loads((tmp_path / "locomotion_ant" / "ppo" / "s0" / "config.json").read_text())["ppo"]["cql"] is False


def test_seeds_start_where_asked_and_the_json_lists_every_run(tmp_path):
    import json
    out = tmp_path / "seeds.json"
    args = ["ablation", "--tasks", "coffee/grasp_lift", "--algos", "ppo", "--seeds", "2", "--first-seed", "7",
            "--preset", "smoke", "--out", str(tmp_path / "abl"), "--set", "run.num_envs=2", "--set",
            "run.max_iterations=2", "--set", "ppo.horizon=4", "--eval-episodes", "2", "--quiet", "--json", str(out)]
    assert main(args) == 0
    d = json.loads(out.read_text())
    assert [(r["seed"], r["arm"]) for r in d["runs"]] == [(7, "ppo"), (8, "ppo")]
    for r in d["runs"]:
        assert r["eval_episodes"] == 2 and 0.0 <= r["success"] <= 1.0 and r["iterations"] == 2
        assert r["env_steps"] == 16 and r["wall_clock_s"] >= 0 and "train_success_rolling" in r
    assert d["preset"] == "smoke" and d["provenance"]["cpus"] >= 1 and "--first-seed 7" in d["command"]
    cell = d["summary"]["coffee/grasp_lift"]["ppo"]
    assert cell["per_seed"] == [r["success"] for r in d["runs"]] and cell["ci95"][0] <= cell["mean"] <= cell["ci95"][1]
    assert d["tests"] == []  # one arm: nothing to test against


def test_the_json_summary_gives_each_arm_its_interval_and_welch_tests_between_arms():
    from mixline.report.ablation import success_summary
    hit = {"env_steps": 100, "wall_s": 60.0}
    rows = [{"task": "t", "arm": arm, "success": x, "reached_90": hit if x and x >= 0.9 else None,
             "env_steps": 1000 * (i + 1) if arm == "hold" else 500}
            for arm, xs in (("hold", (0.5, 0.7, 0.9)), ("lock", (0.2, 0.2)), ("none", (0.2, 0.2, None)))
            for i, x in enumerate(xs)]
    out = success_summary(rows)
    hold = out["summary"]["t"]["hold"]
    assert hold["mean"] == pytest.approx(0.7) and hold["ci95"] == pytest.approx([0.2032, 1.0], abs=1e-4)
    assert hold["reached_90"] == {"runs": 1, "of": 3, "env_steps_mean": 100.0, "wall_s_mean": 60.0}
    assert out["summary"]["t"]["lock"]["reached_90"]["env_steps_mean"] is None
    assert out["summary"]["t"]["none"]["per_seed"] == [0.2, 0.2]  # a run not yet evaluated is left out
    assert hold["env_steps_mean"] == 2000 and out["summary"]["t"]["none"]["env_steps_mean"] == 500
    steps = {t["arms"]: t for t in out["tests"] if t["metric"] == "env_steps"}
    assert steps["lock − hold"]["difference"] == -1500 and steps["none − lock"]["p"] is None
    tests = {t["arms"]: t for t in out["tests"] if t["metric"] == "success"}
    assert set(tests) == {"lock − hold", "none − hold", "none − lock"}
    assert tests["lock − hold"]["difference"] == pytest.approx(-0.5) and 0 < tests["lock − hold"]["p"] < 0.1
    assert tests["none − lock"]["t"] is None and tests["none − lock"]["difference"] == 0  # no spread in either


def test_table_gives_the_final_tenth_mean_std_and_interval_over_seeds(tmp_path):
    import json

    from mixline.report.ablation import table
    dirs = []
    for s, final in enumerate((10.0, 20.0)):
        d = tmp_path / f"s{s}"
        d.mkdir()
        rows = [{"env_steps": 100 * (i + 1), "rollout/return": 0.0 if i < 18 else final} for i in range(20)]
        (d / "history.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
        dirs.append(d)
    md = table({"locomotion/ant": {"ppo": dirs}}, {str(d): 120.0 for d in dirs})
    half = 12.706 * 50**0.5 / 2**0.5  # t(1) · std / sqrt(2), std = sqrt(50)
    assert (f"| locomotion/ant | ppo | 2 | return 15 ± 7.07 ({15 - half:.3g} to {15 + half:.3g}) | "
            f"10, 20 | 2000 | 2.0 |") in md


def test_an_interrupted_run_is_not_recorded_as_finished(tmp_path, monkeypatch):
    import types

    import mixline.workflows.training
    # what training returns when SIGINT/SIGTERM stopped it (saved, resumable)
    monkeypatch.setattr(mixline.workflows.training, "train", lambda spec: types.SimpleNamespace(stop="interrupted"))
    args = ["ablation", "--tasks", "ant", "--algos", "ppo", "--seeds", "1", "--out", str(tmp_path), "--quiet"]
    assert main(args) == 130
    assert not (tmp_path / "locomotion_ant" / "ppo" / "s0" / "done.json").exists()


def test_report_only_trains_nothing_and_reports_the_finished_runs(tmp_path, capsys):
    base = ["ablation", "--tasks", "ant", "--algos", "ppo", "--preset", "smoke", "--out", str(tmp_path),
            "--set", "run.num_envs=2", "--set", "run.max_iterations=2", "--set", "ppo.horizon=4"]
    assert main(base + ["--seeds", "1", "--report-only"]) == 2
    assert "no finished run" in capsys.readouterr().err
    assert main(base + ["--seeds", "1"]) == 0
    capsys.readouterr()
    assert main(base + ["--seeds", "3", "--report-only"]) == 0  # seeds 1 and 2 were never run
    assert "| locomotion/ant | ppo | 1 | return " in capsys.readouterr().out
    assert not (tmp_path / "locomotion_ant" / "ppo" / "s1").exists()


def test_welch_test_matches_the_hand_computed_statistic():
    from mixline.report.ablation import welch
    t, df, p = welch([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    # difference 3, standard error sqrt(1/3 + 1/3); equal variances and sizes: Welch d.o.f. = 4
    assert t == pytest.approx(3 / (2 / 3) ** 0.5) and df == pytest.approx(4.0)
    assert 0.02 < p < 0.05  # t(4) quantiles: 2.776 (p = 0.05) < 3.674 < 3.747 (p = 0.02)
    assert welch([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])[2] == pytest.approx(1.0)


def test_table_tests_every_pair_of_arms_and_says_when_there_is_no_spread(tmp_path):
    import json

    from mixline.report.ablation import table
    runs = {}
    for algo, finals in (("ppo", (10.0, 20.0, 30.0)), ("ppo_cql", (40.0, 50.0, 60.0))):
        runs[algo] = []
        for s, final in enumerate(finals):
            d = tmp_path / algo / f"s{s}"
            d.mkdir(parents=True)
            rows = [{"env_steps": 100 * (i + 1), "rollout/return": final, "rollout/success_rolling": 0.0,
                     "rollout/subgoal_spoon_arm": final / 100, "rollout/subgoal_cup_arm": 0.0} for i in range(10)]
            (d / "history.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
            runs[algo].append(d)
    md = table({"coffee/grasp_lift": runs}, {})
    assert "| coffee/grasp_lift | return | ppo_cql − ppo | 30 | t = 3.67, 4.0 d.o.f., p = 0.021 |" in md
    assert "| coffee/grasp_lift | success | ppo_cql − ppo | 0 | no spread in either arm |" in md
    assert "Welch" not in table({"coffee/grasp_lift": {"ppo": runs["ppo"]}}, {})  # one arm: nothing to test
    three = table({"coffee/grasp_lift": {**runs, "placebo": runs["ppo"]}}, {})  # every pair of arms
    assert "| coffee/grasp_lift | return | placebo − ppo | 0 | t = 0.00, 4.0 d.o.f., p = 1 |" in three
    assert "| coffee/grasp_lift | return | placebo − ppo_cql | -30 | t = -3.67, 4.0 d.o.f., p = 0.021 |" in three


def test_table_reports_how_the_constraint_behaved_in_cql_runs(tmp_path):
    import json

    from mixline.report.ablation import constraint_summary, table
    d = tmp_path / "ppo_cql" / "s0"
    d.mkdir(parents=True)
    rows = [{"env_steps": 100 * (i + 1), "rollout/return": 1.0, "cql/gap": g, "cql/alpha_prime": a}
            for i, (g, a) in enumerate(((-1.0, 1.0), (0.5, 0.8), (-0.5, 0.6), (0.2, 0.7)))]
    (d / "history.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    md = table({"locomotion/ant": {"ppo_cql": [d]}}, {})
    assert "| locomotion/ant | ppo_cql | s0 | -0.2 | -1 to 0.5 | n/a | 0.6 to 1, 0.7 at the end |" in md  # not logged
    for r, bound in zip(rows, (0.0, 1.0, 0.25, 0.75)):
        r["cql/bound_fraction"] = bound
    (d / "history.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    md = table({"locomotion/ant": {"ppo_cql": [d]}}, {})
    assert "| locomotion/ant | ppo_cql | s0 | -0.2 | -1 to 0.5 | 50% | 0.6 to 1, 0.7 at the end |" in md
    c = constraint_summary(d)
    assert c["bound_fraction"] == 0.5 and c["alpha_prime_last"] == 0.7
    assert c["alpha_prime_course"][0] == [100, 1.0] and c["alpha_prime_course"][-1] == [400, 0.7]
    ppo = tmp_path / "ppo" / "s0"
    ppo.mkdir(parents=True)
    (ppo / "history.jsonl").write_text(json.dumps({"env_steps": 100, "rollout/return": 1.0}))
    assert "gap" not in table({"locomotion/ant": {"ppo": [ppo]}}, {})  # no CQL term: no constraint table
    assert constraint_summary(ppo) is None


def test_an_unfinished_run_resumes_with_the_new_budget(tmp_path, capsys):
    import json
    base = ["ablation", "--tasks", "ant", "--algos", "ppo", "--seeds", "1", "--preset", "smoke", "--out", str(tmp_path),
            "--set", "run.num_envs=2", "--set", "ppo.horizon=4", "--quiet"]
    assert main(base + ["--set", "run.max_iterations=2"]) == 0
    run = tmp_path / "locomotion_ant" / "ppo" / "s0"
    (run / "done.json").unlink()  # as if stopped before its end: it has a checkpoint, no done.json
    assert main(base + ["--task-set", "ant:run.max_iterations=4"]) == 0
    assert json.loads((run / "done.json").read_text())["iterations"] == 4
    assert [json.loads(r)["iteration"] for r in (run / "history.jsonl").read_text().splitlines()] == [1, 2, 3, 4]


def test_eval_episodes_evaluates_each_finished_run_once_and_adds_eval_rows(tmp_path, capsys):
    import json
    base = ["ablation", "--tasks", "ant", "--algos", "ppo", "--seeds", "1", "--preset", "smoke", "--out", str(tmp_path),
            "--set", "run.num_envs=2", "--set", "run.max_iterations=2", "--set", "ppo.horizon=4"]
    assert main(base) == 0
    run = tmp_path / "locomotion_ant" / "ppo" / "s0"
    assert not (run / "eval.json").exists() and "eval return" not in capsys.readouterr().out
    assert main(base + ["--report-only", "--eval-episodes", "2", "--eval-seed", "7"]) == 0  # finished: evaluated now
    ev = json.loads((run / "eval.json").read_text())
    assert ev["episodes"] == 2 and ev["seed"] == 7 and ev["trained_iterations"] == 2
    out, err = capsys.readouterr()
    assert f"| locomotion/ant | ppo | 1 | eval return {ev['mean_return']:.3g} ± 0 " in out and "evaluating" in err
    assert main(base + ["--eval-episodes", "2"]) == 0
    assert "evaluating" not in capsys.readouterr().err  # evaluated once, kept
    assert main(base + ["--eval-episodes", "-1"]) == 2
    assert "--eval-episodes must be >= 0" in capsys.readouterr().err


def test_eval_rows_only_where_every_run_of_the_task_was_evaluated(tmp_path):
    import json

    from mixline.report.ablation import table
    runs = {}
    for algo, rates in (("ppo", (0.25, 0.5)), ("ppo_cql", (0.75, 1.0))):
        runs[algo] = []
        for s, rate in enumerate(rates):
            d = tmp_path / algo / f"s{s}"
            d.mkdir(parents=True)
            rows = [{"env_steps": 100, "rollout/return": 1.0, "rollout/success_rolling": 0.0}]
            (d / "history.jsonl").write_text(json.dumps(rows[0]))
            (d / "eval.json").write_text(json.dumps({"success_rate": rate, "mean_return": 3.0}))
            runs[algo].append(d)
    md = table({"coffee/insert": runs}, {})
    assert "| coffee/insert | ppo_cql | 2 | eval success 0.875 ± 0.177 " in md and "| 0.75, 1 | 100 |" in md
    assert "| coffee/insert | eval success | ppo_cql − ppo | 0.5 | t = 2.83, 2.0 d.o.f." in md
    (runs["ppo"][1] / "eval.json").unlink()
    assert "eval success" not in table({"coffee/insert": runs}, {})


def test_heldout_reach_and_phase_history_from_a_runs_history(tmp_path):
    import json

    from mixline.report.ablation import first_reaching, heldout_curve, phase_history, plot, trained_with
    rows = [{"iteration": i, "env_steps": 1000 * i, "elapsed_s": 2.0 * i, "wait/phase_success": i / 10,
             "wait/phase_name": "spoon_grasp" if i < 3 else ("cup_grasp" if i < 5 else "lift")} for i in range(1, 9)]
    for i, s in ((2, 0.1), (4, 0.85), (6, 0.92), (8, 0.97)):
        rows[i - 1]["eval/success"] = s
    d = tmp_path / "run"
    d.mkdir()
    (d / "history.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    x, y = heldout_curve(d)
    assert x.tolist() == [2000, 4000, 6000, 8000] and y.tolist() == [0.1, 0.85, 0.92, 0.97]
    assert first_reaching(d, 0.9) == {"iteration": 6, "env_steps": 6000, "wall_s": 12.0}
    assert first_reaching(d, 0.99) is None
    assert [p["phase"] for p in phase_history(d)] == ["spoon_grasp", "cup_grasp", "lift"]
    assert [p["iteration"] for p in phase_history(d)] == [1, 3, 5]
    assert [p["success_at_end"] for p in phase_history(d)] == [0.2, 0.4, 0.8]  # each phase's last row
    (d / "provenance.json").write_text(json.dumps([{"git_commit": "abc", "git_dirty": False, "argv": ["train"]},
                                                   {"git_commit": "abd", "git_dirty": True, "argv": ["resume"]}]))
    (d / "config.json").write_text(json.dumps({"run": {"max_minutes": 45.0}, "wait": {"schedule": "paper"},
                                               "warm_start": {"episodes": 0}}))
    record = trained_with(d)
    assert [s["git_commit"] for s in record["starts"]] == ["abc", "abd"] and record["starts"][1]["git_dirty"]
    assert (record["max_minutes"], record["wait"], record["warm_start_episodes"]) == (45.0, {"schedule": "paper"}, 0)
    png = plot({"coffee/grasp_lift": {"lock": [d]}}, tmp_path / "a.png")
    assert png.stat().st_size > 0


def test_merging_per_seed_jsons_gives_what_one_command_over_both_seeds_gives(tmp_path, capsys):
    """Seeds trained by separate commands (e.g. in different sessions) merge into the JSON one
    command over all of them writes; a run found twice, an unknown arm or no --json is refused."""
    import json
    base = ["ablation", "--tasks", "coffee/grasp_lift", "--algos", "a=ppo,b=ppo", "--preset", "smoke", "--out",
            str(tmp_path / "abl"), "--set", "run.num_envs=2", "--set", "run.max_iterations=2", "--set", "ppo.horizon=4",
            "--eval-episodes", "2", "--quiet"]
    assert main(base + ["--seeds", "2", "--first-seed", "7", "--json", str(tmp_path / "both.json")]) == 0
    for s in (7, 8):  # finished runs are reported, not trained again
        assert main(base + ["--seeds", "1", "--first-seed", str(s), "--json", str(tmp_path / f"s{s}.json")]) == 0
    merged = tmp_path / "merged.json"
    assert main(["ablation", "--merge", str(tmp_path / "s8.json"), "--merge", str(tmp_path / "s7.json"),
                 "--json", str(merged)]) == 0
    both, m = (json.loads(p.read_text()) for p in (tmp_path / "both.json", merged))
    assert [(r["arm"], r["seed"]) for r in m["runs"]] == [("a", 7), ("a", 8), ("b", 7), ("b", 8)]
    assert m["summary"] == both["summary"] and m["tests"] == both["tests"] and m["preset"] == "smoke"
    assert [s["runs"] for s in m["merged_from"]] == [2, 2] and merged.with_suffix(".png").stat().st_size > 5_000
    only = tmp_path / "only.json"
    assert main(["ablation", "--merge", f"{tmp_path / 's7.json'}:b", "--json", str(only)]) == 0
    assert [(r["arm"], r["seed"]) for r in json.loads(only.read_text())["runs"]] == [("b", 7)]
    capsys.readouterr()
    for bad, says in (([str(tmp_path / "s7.json"), str(tmp_path / "both.json")], "arm a seed 7 is in both"),
                      ([f"{tmp_path / 's7.json'}:c"], "no run of arm(s) ['c']"),
                      ([str(tmp_path / "abl" / "ablation.md")], "cannot read")):
        assert main(["ablation", *(x for p in bad for x in ("--merge", p)), "--json", str(tmp_path / "x.json")]) == 2
        assert says in capsys.readouterr().err
    assert main(["ablation", "--merge", str(tmp_path / "s7.json")]) == 2
    assert "needs --json" in capsys.readouterr().err
