"""Contact physics: each gripper can grasp its object, lift it 15 cm and hold it without slipping,
squeezing it with about the Franka Hand's rated force, so that a push a real hand shrugs off does
not pull the object out of it."""
import mujoco
import numpy as np
import pytest

from mixline.control.grasp import grasp_waypoints
from mixline.sim import franka, scene
from mixline.sim.index import SceneIndex

CTRL_DT = 1 / 60


class Grasp:
    """One arm of the coffee scene scripted through pre-grasp, grasp, close and a 15 cm lift."""

    def __init__(self, obj: str):
        self.obj = obj
        m = self.m = scene.build_coffee_model()
        d = self.d = mujoco.MjData(m)
        self.idx = idx = SceneIndex.from_model(m)
        arm = 0 if obj == "spoon" else 1
        self.prefix = scene.ARMS[arm]
        qadr = idx.arm_qpos[arm].numpy()
        self.act = np.arange(9) + 9 * arm
        both = np.array(scene.SPOON_ARM_HOME + scene.CUP_ARM_HOME)
        d.qpos[idx.arm_qpos.reshape(-1).numpy()] = both
        d.ctrl[:] = both
        mujoco.mj_forward(m, d)
        pre, at, self.up = grasp_waypoints(obj, d.site(f"{obj}_grasp").xpos.copy())
        d.qpos[qadr[:7]] = pre
        d.ctrl[self.act[:7]] = pre
        mujoco.mj_forward(m, d)
        self.move(pre, at, 0.04, 0.6)
        self.move(at, at, 0.04, 0.6)  # let the servos converge before closing
        self.move(at, at, 0.0, 0.5)  # close
        self.z0 = d.site(f"{obj}_grasp").xpos[2]
        self.move(at, self.up, 0.0, 1.2)
        self.move(self.up, self.up, 0.0, 1.0)  # hold still for a second
        mujoco.mj_kinematics(m, d)

    def move(self, q_from, q_to, fingers, seconds, push=None):
        """Servo targets from q_from to q_to; `push` (3,) N on the object's body meanwhile."""
        body = self.m.body(self.obj).id
        n = int(seconds / CTRL_DT)
        for k in range(n):
            self.d.ctrl[self.act[:7]] = q_from + (q_to - q_from) * min(1.0, (k + 1) / (0.8 * n))
            self.d.ctrl[self.act[7:]] = fingers
            if push is not None:
                self.d.xfrc_applied[body, :3] = push
            mujoco.mj_step(self.m, self.d, 4)
        self.d.xfrc_applied[body] = 0.0

    def offset(self) -> np.ndarray:
        return self.d.site(f"{self.obj}_grasp").xpos - self.d.site(f"{self.prefix}grip").xpos

    def contact(self, side: str) -> np.ndarray:
        return self.d.sensordata[self.idx.sensors[f"contact/{self.prefix}{side}_{self.obj}"]]

    def both_fingers(self) -> bool:
        return all(self.contact(s)[0] > 0 for s in ("left", "right"))


@pytest.mark.parametrize("obj", ["spoon", "cup"])
def test_grasp_lift_and_hold(obj):
    g = Grasp(obj)
    lifted = g.d.site(f"{obj}_grasp").xpos[2] - g.z0
    slip = np.linalg.norm(g.offset())
    assert lifted > 0.13, f"{obj} lifted only {lifted:.3f} m"
    assert slip < 0.01, f"{obj} slipped {slip:.3f} m from the grip point"
    assert g.both_fingers(), f"{obj} not held by both fingers"


@pytest.mark.parametrize("obj", ["spoon", "cup"])
def test_grip_squeezes_and_withstands_a_push(obj):
    """Each finger presses with most of the rated 70 N, and 15 N pushes along each axis (a knock
    from the other arm or the cup's rim) move the object less than 1 cm in the hand. With the
    fingers' old stiffness (kp 1000) the spoon was squeezed with 6 N and a 5 N push took it."""
    g = Grasp(obj)
    squeeze = [float(np.linalg.norm(g.contact(s)[1:4])) for s in ("left", "right")]
    assert min(squeeze) > 0.8 * franka.FINGER_FORCE, f"{obj} squeezed with only {squeeze} N"
    before = g.offset().copy()
    for axis in range(3):
        g.move(g.up, g.up, 0.0, 0.25, push=15.0 * np.eye(3)[axis] * (-1 if axis == 2 else 1))
    g.move(g.up, g.up, 0.0, 0.3)
    moved = float(np.linalg.norm(g.offset() - before))
    assert moved < 0.01, f"{obj} moved {moved:.3f} m in the hand under 15 N pushes"
    assert g.both_fingers(), f"{obj} pushed out of the hand"
