"""Offscreen rendering (`mixline.sim.render`) and `mixline play`. Skipped where no EGL context can
be created (headless machine without an EGL driver)."""
import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from mixline.cli import main
from mixline.envs.registry import make_env
from mixline.sim.render import Renderer, RenderUnavailable

W, H = 160, 120


@pytest.fixture(scope="module")
def env():
    e = make_env("coffee/grasp_lift", num_envs=2, seed=0)
    e.reset()
    yield e
    e.close()


@pytest.fixture(scope="module")
def renderer(env):
    r = Renderer()
    try:
        r.render(env, 0, "front", W, H)
    except RenderUnavailable as err:
        pytest.skip(f"offscreen rendering unavailable: {err}")
    yield r
    r.close()


def test_frames_shape_dtype_and_content(env, renderer):
    front = renderer.render(env, 0, "front", W, H)
    top = renderer.render(env, 1, "top", W, H)
    for img in (front, top):
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        assert img.std() > 10, "frame is (nearly) constant"
    assert np.abs(front.astype(int) - top.astype(int)).mean() > 10, "the two cameras look the same"
    big = renderer.render(env, 0, "front", 320, 240)  # size change re-creates the GL renderer
    assert big.shape == (240, 320, 3)


def test_bad_camera_and_env_id(env, renderer):
    with pytest.raises(ValueError, match="unknown camera 'side'.*front, top"):
        renderer.render(env, 0, "side", W, H)
    with pytest.raises(IndexError):
        renderer.render(env, 2, "front", W, H)


def test_play_writes_gif_with_expected_frames(tmp_path, renderer, capsys):
    out = tmp_path / "sub" / "x.gif"  # parent folders are created
    rc = main(["play", "--random", "--steps", "20", "--out", str(out), "--width", str(W), "--height", str(H)])
    assert rc == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.stat().st_size > 0
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 10  # every 2nd of 20 control steps
    assert frames.shape[1:3] == (H, W)


def test_play_needs_a_policy_or_random_a_one_line_error(tmp_path, capsys):
    for args in ([], ["runs/x", "--random"]):
        rc = main(["play", *args, "--steps", "5", "--out", str(tmp_path / "x.gif")])
        assert rc == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "CHECKPOINT" in err and "--random" in err
    assert not (tmp_path / "x.gif").exists()


def test_play_renders_a_trained_policy(tmp_path, renderer, capsys):
    run = tmp_path / "run"
    assert main(["train", "--task", "coffee/grasp_lift", "--preset", "smoke", "--run-dir", str(run), "--quiet",
                 *[x for kv in ("run.num_envs=2", "ppo.horizon=4", "run.max_iterations=1", "wait=off")
                   for x in ("--set", kv)]]) == 0
    capsys.readouterr()
    out = tmp_path / "policy.gif"
    assert main(["play", str(run), "--steps", "8", "--out", str(out), "--width", str(W), "--height", str(H)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 4 and frames.shape[1:3] == (H, W)
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0  # the arms moved


def test_egl_is_the_default_when_mujoco_gl_is_unset(renderer):
    # mujoco reads MUJOCO_GL once at import and then picks GLFW (needs a display); the renderer
    # must still get an EGL context, even with mujoco imported first.
    code = ("import mujoco, mixline\nfrom mixline.sim.render import Renderer\n"
            "e = mixline.make_env('coffee/grasp_lift', 1); e.reset()\n"
            "print(Renderer().render(e, 0, 'front', 64, 48).std() > 5)")
    envvars = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    res = subprocess.run([sys.executable, "-c", code], env=envvars, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "True"
