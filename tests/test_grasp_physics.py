"""Contact physics: each gripper can grasp its object, lift it 15 cm and hold it without slipping."""
import mujoco
import numpy as np
import pytest

from mixline.control.grasp import grasp_waypoints
from mixline.sim import scene
from mixline.sim.index import SceneIndex

CTRL_DT = 1 / 60


@pytest.mark.parametrize("obj", ["spoon", "cup"])
def test_grasp_lift_and_hold(obj):
    m = scene.build_coffee_model()
    d = mujoco.MjData(m)
    idx = SceneIndex.from_model(m)
    arm = 0 if obj == "spoon" else 1
    qadr = idx.arm_qpos[arm].numpy()
    act = np.arange(9) + 9 * arm
    both = np.array(scene.SPOON_ARM_HOME + scene.CUP_ARM_HOME)
    d.qpos[idx.arm_qpos.reshape(-1).numpy()] = both
    d.ctrl[:] = both
    mujoco.mj_forward(m, d)
    grasp = d.site(f"{obj}_grasp").xpos.copy()
    pre, at, up = grasp_waypoints(obj, grasp)
    d.qpos[qadr[:7]] = pre
    d.ctrl[act[:7]] = pre
    mujoco.mj_forward(m, d)

    def move(q_from, q_to, fingers, seconds):
        n = int(seconds / CTRL_DT)
        for k in range(n):
            d.ctrl[act[:7]] = q_from + (q_to - q_from) * min(1.0, (k + 1) / (0.8 * n))
            d.ctrl[act[7:]] = fingers
            mujoco.mj_step(m, d, 4)

    move(pre, at, 0.04, 0.6)
    move(at, at, 0.04, 0.6)  # let the servos converge before closing
    move(at, at, 0.0, 0.5)  # close
    z0 = d.site(f"{obj}_grasp").xpos[2]
    move(at, up, 0.0, 1.2)
    move(up, up, 0.0, 1.0)  # hold still for a second
    mujoco.mj_kinematics(m, d)
    lifted = d.site(f"{obj}_grasp").xpos[2] - z0
    slip = np.linalg.norm(d.site(f"{obj}_grasp").xpos - d.site(f"{scene.ARMS[arm]}grip").xpos)
    prefix = scene.ARMS[arm]
    both_fingers = all(d.sensordata[idx.sensors[f"contact/{prefix}{s}_{obj}"]][0] > 0 for s in ("left", "right"))
    assert lifted > 0.13, f"{obj} lifted only {lifted:.3f} m"
    assert slip < 0.01, f"{obj} slipped {slip:.3f} m from the grip point"
    assert both_fingers, f"{obj} not held by both fingers"
