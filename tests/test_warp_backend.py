"""MuJoCo Warp backend against the CPU backend: on Warp's CPU device (no GPU needed), or on a GPU
with MIXLINE_WARP_DEVICE=cuda (benchmarks/gpu_check.sh).

Kernel compilation takes a while on the first run (cached under ~/.cache/warp afterwards), so the
module builds its backends once."""
import os

import pytest
import torch

pytest.importorskip("mujoco_warp")

import mixline  # noqa: E402
from mixline.sim.scene import PhysicsOptions, build_coffee_model  # noqa: E402
from mixline.sim.warp import WarpBackend  # noqa: E402

pytestmark = pytest.mark.slow
DEVICE = os.environ.get("MIXLINE_WARP_DEVICE", "cpu")  # a Warp device
N, SUBSTEPS, HORIZON = 4, 4, 15
# Stated tolerance after HORIZON control steps (60 physics steps) from the same state with the same
# controls: float32 (Warp) against float64 (MuJoCo C) with contacts, measured drift is well below.
TOL_Q, TOL_POS, TOL_QUAT = 2e-3, 2e-3, 5e-3


@pytest.fixture(scope="module")
def pair():
    """A CPU coffee env (its task gives the joint layout) and a Warp backend of the same model."""
    env = mixline.make_env("coffee/grasp_lift", num_envs=N, seed=0, num_threads=1, gripper="auto")
    warp = WarpBackend(env.backend.model, N, SUBSTEPS, device=DEVICE)
    yield env, warp
    env.close()
    warp.close()


def host(t: torch.Tensor) -> torch.Tensor:
    return t.detach().cpu().double()


def _start_states(env):
    """N different states: reset noise, then a few steps of random actions."""
    env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        env.step(0.3 * torch.randn(N, env.action_dim, generator=gen))
    return env.backend.get_state(range(N))


def test_buffers_are_views_of_the_warp_arrays(pair):
    _, warp = pair
    assert warp.qpos.shape == (N, warp.model.nq) and warp.site_xmat.shape == (N, warp.model.nsite, 9)
    warp.ctrl[1, 3] = 0.25  # written through the torch view, read by Warp
    assert float(warp._d.ctrl.numpy()[1, 3]) == pytest.approx(0.25)


def test_same_states_and_controls_give_the_same_trajectory(pair):
    env, warp = pair
    cpu, task = env.backend, env.task
    states = _start_states(env)
    cpu.set_state(range(N), states)
    warp.set_state(range(N), states)
    warp.ctrl[:] = cpu.ctrl.to(warp.ctrl)
    gen = torch.Generator().manual_seed(1)
    for _ in range(HORIZON):
        step = 0.02 * (2 * torch.rand(cpu.ctrl.shape, generator=gen, dtype=torch.float64) - 1)
        cpu.ctrl[:] = cpu.ctrl + step
        warp.ctrl[:] = warp.ctrl + step.to(warp.ctrl)
        cpu.step()
        warp.step()
    arm, obj = task.q_adr, task.object_qpos  # arm joints; spoon and cup poses (pos 3 + quat 4 each)
    wq = host(warp.qpos)
    dq = (wq[:, arm] - cpu.qpos[:, arm]).abs().max().item()
    objs_w, objs_c = wq[:, obj].reshape(N, 2, 7), cpu.qpos[:, obj].reshape(N, 2, 7)
    dpos = (objs_w[..., :3] - objs_c[..., :3]).abs().max().item()
    # q and -q are the same rotation
    dquat = torch.minimum((objs_w[..., 3:] - objs_c[..., 3:]).abs().amax(-1),
                          (objs_w[..., 3:] + objs_c[..., 3:]).abs().amax(-1)).max().item()
    assert dq < TOL_Q and dpos < TOL_POS and dquat < TOL_QUAT, (dq, dpos, dquat)
    # derived buffers follow the state
    assert (host(warp.site_xpos) - cpu.site_xpos).abs().max().item() < 5e-3
    assert torch.allclose(host(warp.time), cpu.time, atol=1e-4)


def test_reset_of_a_subset_leaves_the_other_worlds_alone(pair):
    _, warp = pair
    model = warp.model
    warp.step()
    before = warp.qpos.clone()
    qpos = before[[1]].clone()
    qpos[0, 0] += 0.1
    warp.reset_to([1], qpos, torch.zeros(1, model.nv, device=warp.device), warp.ctrl[[1]].clone())
    assert torch.equal(warp.qpos[[0, 2, 3]], before[[0, 2, 3]])
    assert warp.qpos[1, 0].item() == pytest.approx(before[1, 0].item() + 0.1, abs=1e-6)
    assert warp.time[1].item() == 0.0


def test_snapshot_restore_repeats_the_steps(pair):
    _, warp = pair
    snap = warp.snapshot()
    warp.step()
    warp.step()
    after = warp.qpos.clone()
    warp.restore(snap)
    warp.step()
    warp.step()
    assert torch.equal(warp.qpos, after)


def test_overflow_is_an_error_not_wrong_physics():
    model = build_coffee_model(PhysicsOptions(timestep=1 / 60 / SUBSTEPS))
    tiny = WarpBackend(model, 2, SUBSTEPS, device=DEVICE, contacts_per_world=1)
    with pytest.raises(RuntimeError, match="overflow.*contacts_per_world"):
        tiny.step()


def test_coffee_env_runs_on_warp_with_the_same_task_code():
    env = mixline.make_env("coffee/grasp_lift", num_envs=2, seed=0, device="warp-cpu" if DEVICE == "cpu" else DEVICE,
                           gripper="auto")
    obs = env.reset()
    for _ in range(3):
        obs, rew, term, trunc, info = env.step(torch.zeros(2, env.action_dim))
    assert obs.shape == (2, 74) and torch.isfinite(obs).all() and torch.isfinite(rew).all()
    with pytest.raises(mixline.ConfigError, match="env.sim"):
        mixline.make_env("coffee/grasp_lift", num_envs=2, device="warp-cpu", sim={"contacts": 3})


def test_eval_on_warp_prints_clean_json(capsys):
    """Warp's banner and module-load lines must not land in stdout next to --json."""
    import json
    from pathlib import Path

    from mixline.cli import main
    ckpt = Path(__file__).resolve().parents[1] / "checkpoints" / "grasp_lift" / "policy_checkpoint.pt"
    assert main(["eval", str(ckpt), "--episodes", "2", "--num-envs", "2",
                 "--device", "warp-cpu" if DEVICE == "cpu" else DEVICE, "--set", "env.episode_length=5",
                 "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 2 and out["env_config"]["episode_length"] == 5


def test_quat_to_mat_matches_mujoco():
    # mujoco-warp >= 4.1 keeps site frames as quaternions; the backend turns them into MuJoCo's xmat
    import mujoco
    import numpy as np

    from mixline.sim.warp import quat_to_mat
    q = torch.randn(20, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    q = q / q.norm(dim=-1, keepdim=True)
    for row, mat in zip(q.numpy(), quat_to_mat(q).numpy()):
        ref = np.zeros(9)
        mujoco.mju_quat2Mat(ref, row)
        np.testing.assert_allclose(mat.reshape(-1), ref, atol=1e-12)
