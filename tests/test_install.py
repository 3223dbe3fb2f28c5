"""mixline installs like a library: a wheel built from this tree, installed apart from it, finds its
presets (package data) and trains from any directory."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(600)
def test_installed_wheel_trains_with_a_shipped_preset_outside_the_source_tree(tmp_path):
    wheels, site, work, tree = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere", tmp_path / "tree"
    work.mkdir()
    # build from a copy, so the build leaves nothing in the checkout
    shutil.copytree(ROOT / "src", tree / "src", ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, tree / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", str(tree), "--no-deps", "--no-build-isolation", "-w", str(wheels)], check=True,
                   cwd=tmp_path)
    wheel = next(wheels.glob("mixline-*.whl"))
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True, cwd=tmp_path)
    env = {**os.environ, "PYTHONPATH": str(site)}  # the wheel's mixline first; torch, mujoco from this env
    where = subprocess.run([sys.executable, "-c", "import mixline; print(mixline.__file__)"], env=env, cwd=work,
                           check=True, capture_output=True, text=True).stdout.strip()
    assert where.startswith(str(site)), where
    out = subprocess.run([sys.executable, "-m", "mixline", "train", "--task", "coffee/grasp_lift", "--preset", "smoke",
                          "--set", "run.max_iterations=1", "--set", "run.num_envs=2", "--set", "ppo.horizon=4",
                          "--run-dir", str(work / "run"), "--quiet"], env=env, cwd=work, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["iterations"] == 1 and (work / "run" / "policy_checkpoint.pt").is_file()
    for kind in ("train", "offline", "run"):  # every preset family travels with the wheel
        assert (site / "mixline" / "configs" / kind / "smoke.yaml").is_file(), kind
