"""Scripted expert for the coffee tasks: a batched per-env phase machine over task-space goals,
turned into the env's 18-dim relative joint-target actions by differential IK.

Every control step, for all envs at once (torch, no per-env Python loops):

1. read the simulator state (`env.task.state()`) and advance each env's phase (a tensor);
2. compute each arm's goal TCP pose from its phase and the *measured* object poses: goals are
   stated for the objects (spoon tip, cup base) and mapped to the TCP through the hand-object
   transform measured that step, so a grasp that is a little off, or slips, is compensated;
3. move a commanded TCP pose toward the goal at a bounded linear and angular speed;
4. `ik_iters` damped-least-squares steps on the Panda's geometric Jacobian (the DH model,
   `PandaKinematics`), warm-started from the env's current joint targets, with a null-space pull
   toward a nominal posture, give joint targets q*; the action is
   a = (q* - targets) / action_gain, scaled down uniformly so that |a| <= 1 (the largest step is
   0.125 rad), and for the fingers a = clip((f* - targets) / gain, -1, 1) with f* = 0.04 (open) or
   0 (closed).

The expert never writes `env.task.targets`; it only emits actions. Phases:

    APPROACH -> DESCEND -> CLOSE -> LIFT -> LIFTED            (stage 1: grasp_lift)
    -> TRANSPORT -> ALIGN -> LOWER -> INSERTED                (stage 2: insert)
    -> STIR -> STIRRED                                        (stage 3: stir)

An env that was just reset (its `episode_step` is 0) starts at the first phase of the env's stage:
APPROACH for grasp_lift and full, TRANSPORT for insert (from a bank of stage-1 end states), STIR
for stir (from a bank of insert end states). The last phase of a stage task holds its pose.

Grasp: spoon from above (TCP pointing down, fingers across the handle), cup from the side pitched
60 degrees (the frames of `control.grasp`), 6 cm pre-grasp along the approach axis, fingers closed
by driving their targets to 0, both lifted 15 cm.

Insertion geometry (`ExpertConfig`; found by a multi-start IK search with collision checks of
both arms, the objects in hand, at the inserted pose): the cup goes to `cup_meet` (base centre
(0.45, -0.05, 0.25), rim 0.345 m above the table) with the cup hand yawed 90 degrees about the
vertical, i.e. approaching from the cup arm's side (-y) and still pitched 60 degrees, so the cup
stays upright; the spoon hangs 80 degrees below horizontal, its upper end leaning toward the
spoon arm (+y), away from the cup hand, the spoon hand reaching horizontally toward -y. Each arm
stays on its own side; the closest approach is ~1.5 cm (spoon to the cup hand's fingers) and
~2.3 cm (hand to hand). TRANSPORT moves both arms in joint space (smoothstep) to these nominal
postures (spoon tip `stage_height` above the rim): a task-space path for the spoon arm's large
turn could end on a wrist branch that hits the cup arm. ALIGN brings the tip over the measured cup
axis, LOWER puts it `insert_depth` below the rim, with an integral correction of the lateral tip
error (servo sag). STIR moves the tip on a circle of `stir_radius` about the measured cup axis
(spoon orientation fixed; the bowl stays clear of the wall and the rim).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mixline.control.ik import PandaKinematics, rot_exp, rot_log, solve_pose_ik
from mixline.sim import scene
from mixline.sim.franka import FINGER_MAX

# Phases (per env).
APPROACH, DESCEND, CLOSE, LIFT, LIFTED, TRANSPORT, ALIGN, LOWER, INSERTED, STIR, STIRRED = range(11)
PHASE_NAMES = ("approach", "descend", "close", "lift", "lifted", "transport", "align", "lower",
               "inserted", "stir", "stirred")
START_PHASE = {"grasp_lift": APPROACH, "full": APPROACH, "insert": TRANSPORT, "stir": STIR}
END_PHASE = {"grasp_lift": LIFTED, "insert": INSERTED, "stir": STIRRED, "full": STIRRED}


@dataclass(frozen=True)
class ExpertConfig:
    # Grasp and lift.
    pre_grasp: float = 0.06  # approach starts this far back along the gripper's approach axis
    lift: float = 0.15  # lift both objects this high (success needs 10 cm)
    approach_speed: float = 0.30  # m/s of the commanded TCP in free motion
    descend_speed: float = 0.12  # m/s onto the grasp and while lowering into the cup
    turn_speed: float = 1.6  # rad/s of the commanded TCP orientation
    close_steps: int = 36  # finger targets 0.04 -> 0 takes 32 steps at full speed
    lifted_steps: int = 14  # hold after the lift before going on (full task)
    # Meeting pose: cup base centre, hand yaw about world z (0 = the grasp's +x approach).
    cup_meet: tuple = (0.45, -0.05, 0.25)
    cup_yaw_deg: float = 90.0
    # Spoon in the cup: long axis tilted this far below horizontal, its horizontal part pointing at
    # `spoon_dir_deg` (world yaw), rolled `spoon_roll_deg` about the axis (picks the hand's side).
    spoon_tilt_deg: float = 80.0
    spoon_dir_deg: float = -90.0
    spoon_roll_deg: float = 90.0
    # Seeds of the IK for the nominal meeting postures (null-space attractors from TRANSPORT on):
    # elbow-up solutions near the home poses, found by a multi-start IK search with collision checks.
    meet_seed: tuple = ((-0.273, -0.054, -0.006, -2.371, -1.889, 1.652, -0.001),
                        (0.384, -0.171, 0.0, -2.346, 0.653, 2.273, -0.807))
    stage_height: float = 0.08  # tip this far above the rim while the objects travel
    pre_insert: float = 0.03  # tip this far above the rim before lowering
    insert_depth: float = 0.035  # tip this far below the rim when inserted
    tip_gain: float = 0.04  # integral gain of the closed loop on the measured tip position (per step)
    tip_corr_max: float = 0.02
    align_tol: float = 0.003  # lateral tip error to start lowering
    inserted_steps: int = 14
    # Stirring.
    stir_radius: float = 0.011  # commanded; the servo lag makes the tip circle about 1 cm
    stir_period: float = 2.0  # seconds per turn
    stir_turns: float = 1.25
    stir_ramp: float = 0.5  # seconds spiralling out from the axis to the stir radius
    stir_track_speed: float = 0.5  # m/s cap of the commanded TCP while stirring (follows the circle)
    joint_speed: float = 1.3  # rad/s (mean) of the joint that moves most in joint-space moves
    settle_steps: int = 10
    # Differential IK.
    ik_iters: int = 2
    damping: float = 0.03
    nullspace_gain: float = 0.05
    joint_margin: float = 0.02


def rot_z(angle: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def step_towards(pos, rot, goal_pos, goal_rot, max_dist, max_angle):
    """Move poses (pos (..., 3), rot (..., 3, 3)) toward goals by at most max_dist / max_angle
    (tensors broadcastable to (...,)); returns the new poses and the remaining distance and angle."""
    d = goal_pos - pos
    dist = d.norm(dim=-1)
    pos = pos + d * (max_dist / dist.clamp(min=1e-12)).clamp(max=1.0).unsqueeze(-1)
    w = rot_log(goal_rot @ rot.transpose(-1, -2))
    ang = w.norm(dim=-1)
    rot = rot_exp(w * (max_angle / ang.clamp(min=1e-12)).clamp(max=1.0).unsqueeze(-1)) @ rot
    return pos, rot, (dist - max_dist).clamp(min=0), (ang - max_angle).clamp(min=0)


def cup_grasp_rot(dtype=torch.float64) -> torch.Tensor:
    """TCP frame of the cup grasp (same as `tasks.coffee.frames.grasp_frame('cup')`): pitched 60 degrees."""
    a = math.radians(60)
    z = torch.tensor([math.cos(a), 0.0, -math.sin(a)], dtype=dtype)
    y = torch.tensor([0.0, -1.0, 0.0], dtype=dtype)
    return torch.stack([torch.linalg.cross(y, z), y, z], -1)


def spoon_insert_rot(cfg: ExpertConfig, dtype=torch.float64) -> torch.Tensor:
    """World orientation of the *spoon body* (x = long axis to the tip) while in the cup."""
    phi, alpha, rho = (math.radians(v) for v in (cfg.spoon_tilt_deg, cfg.spoon_dir_deg, cfg.spoon_roll_deg))
    s = torch.tensor([math.cos(phi) * math.cos(alpha), math.cos(phi) * math.sin(alpha), -math.sin(phi)], dtype=dtype)
    e1 = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=dtype), s)
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(s, e1)
    z_tcp = math.cos(rho) * e1 + math.sin(rho) * e2  # gripper approach axis
    y_tcp = torch.linalg.cross(z_tcp, s)
    # spoon frame in the TCP frame at the top grasp: x = x, y = -y, z = -z
    return torch.stack([s, -y_tcp, -z_tcp], -1)


def _where(mask: torch.Tensor, new, old: torch.Tensor) -> torch.Tensor:
    """Per-env select: mask (N,) against tensors with leading dimension N."""
    return torch.where(mask.view(-1, *([1] * (old.dim() - 1))), new, old)


class CoffeeExpert:
    """Batched scripted expert for a coffee env (`coffee/grasp_lift|insert|stir|full`).

    `act()` returns actions (N, 18) in [-1, 1] for the env's current state; call it once before
    every `env.step`. Envs whose `episode_step` is 0 (just reset) restart at the stage's first phase.
    """

    def __init__(self, env, cfg: ExpertConfig = ExpertConfig()):
        self.env, self.task, self.cfg = env, env.task, cfg
        self.stage = env.task.cfg.stage
        dev, dt = env.device, torch.float64
        self.device, self.dtype = dev, dt
        self.dt = env.task.cfg.control_dt
        n = env.num_envs
        self.n = n
        self.kin = PandaKinematics(dt, dev)
        self.base = torch.tensor([scene.SPOON_BASE, scene.CUP_BASE], dtype=dt, device=dev)  # (2, 3)
        self.gain = env.task.action_gain.to(dt)
        self.q_low = env.task.q_low.view(2, 9)[:, :7] + cfg.joint_margin
        self.q_high = env.task.q_high.view(2, 9)[:, :7] - cfg.joint_margin
        self.home = torch.tensor([scene.SPOON_ARM_HOME[:7], scene.CUP_ARM_HOME[:7]], dtype=dt, device=dev)
        # Grasp orientations of the TCP: spoon straight down (x along the spoon), cup pitched 60 deg.
        self.grasp_rot = torch.stack([torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dt)),
                                      cup_grasp_rot(dt)]).to(dev)
        self.cup_meet = torch.tensor(cfg.cup_meet, dtype=dt, device=dev)
        self.cup_meet_rot = rot_z(math.radians(cfg.cup_yaw_deg), dt).to(dev)  # cup body (symmetric)
        self.spoon_rot_in = spoon_insert_rot(cfg, dt).to(dev)
        self.tip_x = scene.SPOON_TIP_X
        self.rim_z = scene.CUP_HEIGHT
        # Nominal postures: home (null-space attractor while grasping), the IK solution of the inserted
        # pose (attractor from TRANSPORT on) and the spoon arm's staging posture (TRANSPORT's goal).
        self.meet_q, self.stage_q = self._nominal_meet_posture()
        # Per-env state.
        self.phase = torch.full((n,), START_PHASE[self.stage], dtype=torch.long, device=dev)
        self.timer = torch.zeros(n, dtype=torch.long, device=dev)
        self.cmd_pos = torch.zeros(n, 2, 3, dtype=dt, device=dev)
        self.cmd_rot = torch.eye(3, dtype=dt, device=dev).repeat(n, 2, 1, 1)
        self.hold_pos = torch.zeros(n, 2, 3, dtype=dt, device=dev)  # grasp-time TCP positions
        self.tip_corr = torch.zeros(n, 3, dtype=dt, device=dev)
        self.stir_t = torch.zeros(n, dtype=dt, device=dev)
        self.fingers = torch.full((n, 2), FINGER_MAX, dtype=dt, device=dev)
        self._started = torch.zeros(n, dtype=torch.bool, device=dev)
        self.q_start = self.home.repeat(n, 1, 1)  # postures at the start of a joint-space move
        self.move_steps = torch.ones(n, dtype=dt, device=dev)
        self.transport_q = torch.stack([self.stage_q, self.meet_q[1]])  # (2, 7)
        self.dist_left = torch.ones(n, 2, dtype=dt, device=dev)  # commanded pose still to go
        self.ang_left = torch.ones(n, 2, dtype=dt, device=dev)
        self.tip_goal = torch.zeros(n, 3, dtype=dt, device=dev)  # spoon tip goal (world), insert/stir

    # -- setup ------------------------------------------------------------------------------------
    def _nominal_meet_posture(self):
        """IK solutions for the nominal inserted pose (objects exactly as grasped), both arms (2, 7),
        and the spoon arm's staging posture (7,) with the tip `stage_height` above the rim."""
        cup_tcp_rot = self.cup_meet_rot @ self.grasp_rot[1]
        cup_tcp = self.cup_meet + self.cup_meet_rot @ torch.tensor([0, 0, scene.CUP_GRASP_Z], dtype=self.dtype)
        tip = self.cup_meet + torch.tensor([0, 0, self.rim_z - self.cfg.insert_depth], dtype=self.dtype)
        rs = self.spoon_rot_in
        spoon_tcp_rot = rs @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=self.dtype))
        spoon_tcp = tip - rs[:, 0] * (self.tip_x - scene.SPOON_GRASP_X)
        seed = torch.tensor(self.cfg.meet_seed, dtype=self.dtype)
        q, err = solve_pose_ik(self.kin, seed, torch.stack([spoon_tcp, cup_tcp]) - self.base,
                               torch.stack([spoon_tcp_rot, cup_tcp_rot]), self.q_low, self.q_high)
        stage_tcp = spoon_tcp + torch.tensor([0, 0, self.cfg.stage_height + self.cfg.insert_depth], dtype=self.dtype)
        q_stage, err2 = solve_pose_ik(self.kin, q[:1], (stage_tcp - self.base[0]).unsqueeze(0),
                                      spoon_tcp_rot.unsqueeze(0), self.q_low[:1], self.q_high[:1])
        if float(torch.cat([err, err2]).max()) > 1e-3:
            raise RuntimeError(f"expert: meeting pose out of reach (IK error {err.tolist()}, {err2.tolist()})")
        return q.to(self.device), q_stage[0].to(self.device)

    # -- per step ---------------------------------------------------------------------------------
    def act(self) -> torch.Tensor:
        st = self.task.state()
        targets = self.task.targets.to(self.dtype).view(self.n, 2, 9)
        fresh = (self.env.episode_step == 0) | ~self._started
        if bool(fresh.any()):
            self._restart(fresh, targets, st)
        self._advance(st)
        self.stir_t = torch.where(self.phase == STIR, self.stir_t + self.dt, self.stir_t)
        goal_pos, goal_rot, speed = self._goals(st)
        c = self.cfg
        self.cmd_pos, self.cmd_rot, self.dist_left, self.ang_left = step_towards(
            self.cmd_pos, self.cmd_rot, goal_pos, goal_rot, speed * self.dt,
            c.turn_speed * self.dt)
        q_star = self._ik(targets[..., :7], self._nominal())
        # TRANSPORT: the spoon arm moves in joint space to its staging posture (a task-space path
        # for its 105-degree turn could pick a wrist branch that collides with the cup arm).
        joint = self.phase == TRANSPORT
        if bool(joint.any()):
            # Smooth (smoothstep) joint-space move from the posture at the phase start.
            u = (self.timer.to(self.dtype) / self.move_steps.clamp(min=1)).clamp(max=1.0)
            u = (u * u * (3 - 2 * u)).view(-1, 1, 1)
            q_move = self.q_start + (self.transport_q - self.q_start) * u
            q_star = _where(joint, q_move, q_star)
            pos, rot, _ = self.kin.fk_jac(q_star)
            self.cmd_pos = _where(joint, pos + self.base, self.cmd_pos)
            self.cmd_rot = _where(joint, rot, self.cmd_rot)
        dq = q_star - targets[..., :7]
        a_arm = dq / self.gain.view(2, 9)[:, :7]
        # Uniform scaling keeps the joint-space direction when a joint would exceed its max step.
        a_arm = a_arm / a_arm.abs().amax(-1, keepdim=True).clamp(min=1.0)
        a_fing = ((self.fingers.unsqueeze(-1) - targets[..., 7:]) / self.gain.view(2, 9)[:, 7:]).clamp(-1, 1)
        self.timer += 1
        return torch.cat([a_arm, a_fing], -1).reshape(self.n, 18).to(torch.float32).clamp(-1, 1)

    def _restart(self, ids, targets, st) -> None:
        pos, rot, _ = self.kin.fk_jac(targets[..., :7])
        self.cmd_pos[ids] = (pos + self.base)[ids]
        self.cmd_rot[ids] = rot[ids]
        self.tip_corr[ids] = 0
        self.phase[ids] = START_PHASE[self.stage]
        if START_PHASE[self.stage] == STIR:
            # Starting inside the cup (bank): take over the lateral offset between where the joint
            # targets put the tip (model) and where it is (sag), so the tip does not jump.
            rel = (st.grip_rot[:, 0].transpose(-1, -2) @ (st.spoon_tip - st.grip_pos[:, 0]).unsqueeze(-1))
            pred = pos[:, 0] + self.base[0] + (rot[:, 0] @ rel).squeeze(-1)
            corr = pred - st.spoon_tip
            corr = corr - (corr * st.cup_up).sum(-1, keepdim=True) * st.cup_up
            self.tip_corr[ids] = corr[ids]
        if START_PHASE[self.stage] == TRANSPORT:
            self._start_transport(ids, targets[..., :7])
        self.timer[ids] = 0
        self.stir_t[ids] = 0
        self.dist_left[ids] = 1.0
        self.ang_left[ids] = 1.0
        self.fingers[ids] = torch.where(self.phase[ids] < CLOSE, FINGER_MAX, 0.0).unsqueeze(-1).to(self.dtype)
        self._started |= ids

    def _enter(self, mask, phase) -> None:
        self.phase = torch.where(mask, phase, self.phase)
        self.timer = torch.where(mask, 0, self.timer)

    def _advance(self, st) -> None:
        """Phase transitions from the measured state."""
        c, ph, t = self.cfg, self.phase, self.timer
        settled = (self.dist_left.amax(1) < 1e-6) & (self.ang_left.amax(1) < 1e-6)
        track = (st.grip_pos - self.cmd_pos).norm(dim=-1).amax(1)
        end = END_PHASE[self.stage]
        nxt = ph.clone()
        nxt = torch.where((ph == APPROACH) & settled & (track < 0.01), DESCEND, nxt)
        nxt = torch.where((ph == DESCEND) & settled & ((track < 0.003) | (t > 60)), CLOSE, nxt)
        nxt = torch.where((ph == CLOSE) & (t >= c.close_steps), LIFT, nxt)
        nxt = torch.where((ph == LIFT) & settled, LIFTED, nxt)
        nxt = torch.where((ph == LIFTED) & (t >= c.lifted_steps) & (end > LIFTED), TRANSPORT, nxt)
        moved = t >= self.move_steps + c.settle_steps
        nxt = torch.where((ph == TRANSPORT) & moved & (track < 0.01), ALIGN, nxt)
        err = self.tip_goal - st.spoon_tip
        lateral = (err - (err * st.cup_up).sum(-1, keepdim=True) * st.cup_up).norm(dim=-1)
        nxt = torch.where((ph == ALIGN) & settled & (lateral < c.align_tol) & (t > 10), LOWER, nxt)
        nxt = torch.where((ph == LOWER) & settled & (t > 10), INSERTED, nxt)
        nxt = torch.where((ph == INSERTED) & (t >= c.inserted_steps) & (end > INSERTED), STIR, nxt)
        nxt = torch.where((ph == STIR) & (self.stir_t >= c.stir_turns * c.stir_period + c.stir_ramp), STIRRED, nxt)
        changed = nxt != ph
        # Grasp bookkeeping on entering CLOSE / leaving LIFT etc.
        self.hold_pos = torch.where((changed & (nxt == CLOSE)).view(-1, 1, 1), self.cmd_pos, self.hold_pos)
        self.fingers = torch.where((nxt >= CLOSE).unsqueeze(-1), 0.0, FINGER_MAX).to(self.dtype)
        self.tip_corr = torch.where((changed & (nxt == ALIGN)).unsqueeze(-1), 0.0, self.tip_corr)
        start_move = changed & (nxt == TRANSPORT)
        self._start_transport(start_move, self.task.targets.to(self.dtype).view(self.n, 2, 9)[..., :7])
        self._enter(changed, nxt)

    def _start_transport(self, mask, q) -> None:
        self.q_start = _where(mask, q, self.q_start)
        span = (self.transport_q - q).abs().amax(-1).amax(-1)
        steps = 1.5 * span / (self.cfg.joint_speed * self.dt)  # smoothstep peaks at 1.5x the mean speed
        self.move_steps = _where(mask, steps, self.move_steps)

    # -- goals ------------------------------------------------------------------------------------
    def _in_hand(self, st):
        """Object poses in their TCP frames (measured): rotation (N, 2, 3, 3), position (N, 2, 3)."""
        g_rot, g_pos = st.grip_rot, st.grip_pos
        rel_rot = g_rot.transpose(-1, -2) @ st.obj_rot
        rel_pos = (g_rot.transpose(-1, -2) @ (st.obj_pos - g_pos).unsqueeze(-1)).squeeze(-1)
        return rel_rot, rel_pos

    def _tcp_for_object(self, obj_pos, obj_rot, rel_pos, rel_rot):
        """TCP pose that puts an object (pose in the TCP frame rel_*) at obj_pos, obj_rot."""
        tcp_rot = obj_rot @ rel_rot.transpose(-1, -2)
        tcp_pos = obj_pos - (tcp_rot @ rel_pos.unsqueeze(-1)).squeeze(-1)
        return tcp_pos, tcp_rot

    def _cup_frame(self, st):
        return st.obj_pos[:, 1], st.obj_rot[:, 1]

    def _tip_goal(self, st) -> torch.Tensor:
        """Where the spoon tip should be now (world), from the measured cup pose and the phase."""
        c = self.cfg
        cup_pos, cup_rot = self._cup_frame(st)
        h = torch.full((self.n,), self.rim_z - c.insert_depth, dtype=self.dtype, device=self.device)
        h = torch.where(self.phase == ALIGN, self.rim_z + c.pre_insert, h)
        # Stir: spiral out to the radius, then circle.
        r = c.stir_radius * (self.stir_t / c.stir_ramp).clamp(max=1.0)
        th = 2 * math.pi * self.stir_t / c.stir_period
        local = torch.stack([r * torch.cos(th), r * torch.sin(th), h], -1)
        local[:, :2] *= (self.phase >= STIR).unsqueeze(-1)
        return cup_pos + (cup_rot @ local.unsqueeze(-1)).squeeze(-1)

    def _goals(self, st):
        c, ph, n = self.cfg, self.phase, self.n
        dt, dev = self.dtype, self.device
        gp = self.cmd_pos.clone()
        gr = self.cmd_rot.clone()
        speed = torch.full((n, 2), c.approach_speed, dtype=dt, device=dev)
        up = torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev)
        grasp = st.grasp_pos  # (N, 2, 3) grasp sites
        approach = self.grasp_rot[:, :, 2]  # (2, 3)

        def put(mask, pos=None, rot=None, v=None, arm=slice(None)):
            if pos is not None:
                gp[:, arm] = _where(mask, pos, gp[:, arm])
            if rot is not None:
                gr[:, arm] = _where(mask, rot, gr[:, arm])
            if v is not None:
                speed[:, arm] = _where(mask, v, speed[:, arm])

        grasp_rot = self.grasp_rot.expand(n, 2, 3, 3)
        put(ph == APPROACH, grasp - c.pre_grasp * approach, grasp_rot)
        put(ph == DESCEND, grasp, grasp_rot, c.descend_speed)
        put(ph == CLOSE, self.hold_pos, grasp_rot)
        lifted = self.hold_pos + c.lift * up
        put((ph == LIFT) | (ph == LIFTED), lifted, grasp_rot, c.descend_speed + 0.05)

        late = ph >= TRANSPORT
        if bool(late.any()):
            rel_rot, rel_pos = self._in_hand(st)
            # Cup: to the meeting point, upright, hand yawed.
            cup_tcp_pos, cup_tcp_rot = self._tcp_for_object(self.cup_meet.expand(n, 3),
                                                            self.cup_meet_rot.expand(n, 3, 3),
                                                            rel_pos[:, 1], rel_rot[:, 1])
            put(late, cup_tcp_pos, cup_tcp_rot, arm=1)
            # Spoon: tip goal from the measured cup (staging: above the meeting point).
            tip = self._tip_goal(st)
            stage_tip = self.cup_meet + torch.tensor([0, 0, self.rim_z + c.stage_height], dtype=dt, device=dev)
            tip = torch.where((ph == TRANSPORT).unsqueeze(-1), stage_tip.expand(n, 3), tip)
            self.tip_goal = tip
            # Integral correction of the lateral tip error (the arms sag under load and the servos
            # lag): only across the cup axis (no wind-up from the lag while lowering), and frozen while
            # stirring (integrating a rotating error would grow the circle).
            integrate = ((ph >= ALIGN) & (ph <= INSERTED)).unsqueeze(-1)
            err = tip - st.spoon_tip
            axis = st.cup_up
            err = err - (err * axis).sum(-1, keepdim=True) * axis
            self.tip_corr = torch.where(integrate, self.tip_corr + c.tip_gain * err, self.tip_corr)
            self.tip_corr = torch.where((ph >= ALIGN).unsqueeze(-1), self.tip_corr, 0.0)
            self.tip_corr = self.tip_corr * (c.tip_corr_max / self.tip_corr.norm(dim=-1, keepdim=True).clamp(
                min=c.tip_corr_max))
            rs = self.spoon_rot_in.expand(n, 3, 3)
            spoon_origin = tip + self.tip_corr - self.tip_x * rs[..., 0]
            sp_pos, sp_rot = self._tcp_for_object(spoon_origin, rs, rel_pos[:, 0], rel_rot[:, 0])
            slow = (ph == LOWER) | (ph == ALIGN)
            put(late, sp_pos, sp_rot, torch.where(slow, c.descend_speed, c.approach_speed), arm=0)
            put(ph >= STIR, v=torch.full((n,), c.stir_track_speed, dtype=dt, device=dev), arm=0)
        return gp, gr, speed

    def _nominal(self) -> torch.Tensor:
        late = (self.phase >= TRANSPORT).view(-1, 1, 1)
        return torch.where(late, self.meet_q, self.home)

    # -- differential IK --------------------------------------------------------------------------
    def _ik(self, q: torch.Tensor, q_nom: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        goal_pos = self.cmd_pos - self.base
        eye6 = torch.eye(6, dtype=self.dtype, device=self.device)
        eye7 = torch.eye(7, dtype=self.dtype, device=self.device)
        for _ in range(c.ik_iters):
            pos, rot, jac = self.kin.fk_jac(q)
            err = torch.cat([goal_pos - pos, rot_log(self.cmd_rot @ rot.transpose(-1, -2))], -1)
            jt = jac.transpose(-1, -2)
            pinv = jt @ torch.linalg.inv(jac @ jt + c.damping ** 2 * eye6)
            dq = (pinv @ err.unsqueeze(-1)).squeeze(-1)
            dq = dq + ((eye7 - pinv @ jac) @ (c.nullspace_gain * (q_nom - q)).unsqueeze(-1)).squeeze(-1)
            q = torch.minimum(torch.maximum(q + dq, self.q_low), self.q_high)
        return q


