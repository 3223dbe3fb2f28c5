"""The bimanual coffee task on a batched backend: resets, action mapping, observation,
success predicates and failure terminations.

Success predicates: see `success.py`; reward terms: see `rewards.py`.
"""
from __future__ import annotations

import numpy as np
import torch

from mixline.config import ConfigError
from mixline.sim import scene
from mixline.sim.franka import FINGER_MAX
from mixline.sim.index import SceneIndex
from mixline.tasks.base import StepResult, Task
from mixline.tasks.coffee import reward_table, rewards, success, terminations
from mixline.tasks.coffee.config import CoffeeConfig
from mixline.tasks.coffee.observation import OBS_DIM, coffee_observation
from mixline.tasks.coffee.state import CoffeeState, StateBuffers, StateReader

ACTION_DIM = 18
STAGES = {"grasp_lift": 0, "insert": 1, "stir": 2, "full": 0}
NUM_STAGES = 3
RECOMPILE_LIMIT = 64  # torch.compile: env configs of one process that each get a compiled graph


class CoffeeTask(Task):
    base_obs_dim = OBS_DIM  # the shared 74 entries; observe_stage appends NUM_STAGES after them
    action_dim = ACTION_DIM
    action_groups = {"spoon_arm": list(range(9)), "cup_arm": list(range(9, 18))}
    state_attrs = ("targets", "unheld", "last_actions", "time_seen", "progress.streak", "progress.stage_reached",
                   "progress.stir_angle", "progress.prev_angle", "progress.was_stirring", "bank_start")

    def __init__(self, cfg: CoffeeConfig, backend, start_states: tuple | None = None):
        """`start_states`: (states (K, nstate) in MuJoCo's full-physics layout, joint targets (K, 18)),
        the state bank `cfg.state_bank` names, read and checked against the model by the caller."""
        self.cfg = cfg
        self.backend = backend
        self.obs_dim = OBS_DIM + (NUM_STAGES if cfg.observe_stage else 0)
        self.episode_length = cfg.episode_length
        m = backend.model
        self.idx = SceneIndex.from_model(m)
        dev = backend.device
        self.device = dev
        i = self.idx
        self.q_adr = i.arm_qpos.reshape(-1).to(dev)
        self.qd_adr = i.arm_dof.reshape(-1).to(dev)
        self.q_low = i.q_low.to(dev)
        self.q_high = i.q_high.to(dev)
        speed = torch.tensor([cfg.arm_speed_scale] * 7 + [cfg.finger_speed_scale] * 2, dtype=torch.float64)
        self.action_gain = (speed.repeat(2) * cfg.control_dt * cfg.action_scale).to(dev)
        self.home_q = torch.tensor(scene.SPOON_ARM_HOME + scene.CUP_ARM_HOME, dtype=torch.float64, device=dev)
        # Default full qpos (arms at home, objects at rest) from the model's reference pose.
        q0 = torch.as_tensor(np.array(m.qpos0), device=dev).clone()
        q0[self.q_adr] = self.home_q
        self.default_qpos = q0
        self.targets = self.home_q.repeat(backend.num_envs, 1)
        self.finger_cols = torch.tensor([7, 8, 16, 17], device=dev)
        self.elbow_limit = self.q_high[[3, 12]] - cfg.elbow_singularity_margin  # joint 4 of each arm
        self.revolute = torch.tensor(([1.0] * 7 + [0.0] * 2) * 2, dtype=torch.float64, device=dev)
        n = backend.num_envs
        self.progress = success.Progress(n, dev)
        self.unheld = torch.zeros(n, dtype=torch.long, device=dev)
        self.last_actions = torch.zeros((n, ACTION_DIM), device=dev)
        self.time_seen = backend.time.clone()
        self.rest_z = torch.tensor([scene.SPOON_POS[2], scene.CUP_POS[2]], dtype=torch.float64, device=dev)
        if bool(cfg.state_bank) != (start_states is not None):
            raise ConfigError("env config state_bank names a bank file: its states must be handed to the task "
                              "(mixline.make_env reads them)")
        self.bank = None if start_states is None else tuple(np.asarray(a, dtype=np.float64) for a in start_states)
        self.bank_start = torch.zeros(n, dtype=torch.bool, device=dev)  # each episode: began from the bank
        if self.bank is not None and self.bank[1].shape[1] != ACTION_DIM:
            raise ConfigError(f"state bank '{cfg.state_bank}' holds {self.bank[1].shape[1]} joint targets, "
                              f"this task has {ACTION_DIM}")
        self.reader = StateReader(i, backend, self.q_adr, self.qd_adr, self.q_low, self.q_high, self.rest_z)
        self.object_qpos = self.reader.qpos_idx[ACTION_DIM:]  # spoon, then cup free joint (2 x 7)
        # auto gripper: the close/open decision of each arm, taken from the state `evaluate` just read
        # (the state the next action starts from), recomputed only for worlds replaced since
        self._grip_ready = torch.zeros((n, 2), dtype=torch.bool, device=dev)
        self._grip_stale = torch.ones(n, dtype=torch.bool, device=dev)
        self._evaluated = (-1, None)  # (backend generation, observation) of the last evaluate
        self._score_compiled = None
        if cfg.compiled:
            # One graph from the raw buffers to the results and the observation. Single-threaded
            # kernels: the physics threads idle meanwhile, and OpenMP threads spinning after a kernel
            # would take their cores. Shapes are fixed (num_envs): no dynamic shapes.
            opts = {"options": {"cpp.threads": 1}} if self.device.type == "cpu" else {}
            rewards.prepare_constants(self.device)
            # Each env config of a process compiles this code once more (a recipe builds more than
            # ten: stages, banks, evaluations, collection); past dynamo's default limit of 8 the
            # later envs ran eager, with a warning.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, RECOMPILE_LIMIT)
            self._score_compiled = torch.compile(self._score, dynamic=False, **opts)

    def success_reward(self) -> float:
        """The full task pays its last stage offset per step once all stages are done (and stage
        terms no more); a stage task's episode has nothing after its success."""
        return reward_table.stage_offsets(self.cfg)[-1] if self.cfg.stage == "full" else 0.0

    def passive_actions(self) -> torch.Tensor | None:
        if self.cfg.gripper != "auto":
            return None
        mask = torch.zeros(ACTION_DIM, dtype=torch.bool, device=self.device)
        mask[self.finger_cols] = True
        return mask

    # -- resets -----------------------------------------------------------------------------
    def reset(self, env_ids: torch.Tensor, generator: torch.Generator) -> None:
        n = len(env_ids)
        if n == 0:
            return
        from_bank = torch.zeros(n, dtype=torch.bool, device=env_ids.device)
        if self.bank is not None:
            f = self.cfg.state_bank_fraction  # no draw at 1: runs from a bank alone replay as before
            from_bank[:] = (True if f >= 1
                            else (torch.rand(n, generator=generator, device=self.device) < f).to(env_ids.device))
        self.bank_start[env_ids] = from_bank
        ids = env_ids[from_bank]
        if len(ids):
            states, targets = self.bank
            rows = torch.randint(len(states), (len(ids),), generator=generator, device=generator.device).cpu().numpy()
            self.backend.set_state(ids, states[rows])
            self.targets[ids] = torch.as_tensor(targets[rows], device=self.device)
            self.backend.ctrl[ids] = self.targets[ids]
        ids = env_ids[~from_bank]
        if len(ids):
            self._reset_home(ids, generator)
        self.after_reset(env_ids)

    def _reset_home(self, env_ids: torch.Tensor, generator: torch.Generator) -> None:
        """Arms at the home pose plus uniform joint noise, fingers open, objects at rest."""
        n = len(env_ids)
        noise = (torch.rand((n, ACTION_DIM), generator=generator, dtype=torch.float64, device=self.device)
                 * 2 - 1) * self.cfg.joint_noise * self.revolute  # fingers start open
        arm_q = torch.clamp(self.home_q + noise, self.q_low, self.q_high)
        qpos = self.default_qpos.repeat(n, 1)
        qpos[:, self.q_adr] = arm_q
        qvel = torch.zeros((n, self.backend.model.nv), dtype=torch.float64, device=self.device)
        self.targets[env_ids] = arm_q
        self.backend.reset_to(env_ids, qpos.cpu().numpy(), qvel.cpu().numpy(), arm_q.cpu().numpy())

    def after_reset(self, env_ids: torch.Tensor) -> None:
        """Clear per-episode bookkeeping of envs whose physics state was just replaced."""
        self.progress.reset(env_ids)
        self._grip_stale[env_ids] = True
        self.unheld[env_ids] = 0
        self.time_seen[env_ids] = self.backend.time[env_ids]

    # -- control ----------------------------------------------------------------------------
    def apply_actions(self, actions: torch.Tensor) -> None:
        self.last_actions = actions
        self.targets = torch.clamp(self.targets + self.action_gain * actions.to(torch.float64),
                                   self.q_low, self.q_high)
        if self.cfg.gripper == "auto":
            if bool(self._grip_stale.any()):
                fresh = self._gripper_ready(self.state())
                self._grip_ready = torch.where(self._grip_stale[:, None], fresh, self._grip_ready)
                self._grip_stale[:] = False
            width = torch.where(self._grip_ready, 0.0, FINGER_MAX).to(self.targets.dtype)
            self.targets[:, self.finger_cols] = width.repeat_interleave(2, dim=1)
        self.backend.ctrl[:] = self.targets

    def _gripper_ready(self, st: CoffeeState) -> torch.Tensor:
        """(N, 2) auto gripper: close when the pads are around the object; with `auto_hold`, a
        gripper that is closed stays closed while its object is in hand (a grasped object that
        shifts in the hand would otherwise fail `around` and be let go). Contact alone never
        closes an open gripper."""
        ready = rewards.around(st) >= 1.5
        if not self.cfg.auto_hold:
            return ready
        closed = self.targets[:, self.finger_cols].view(-1, 2, 2).amax(-1) == 0.0
        return ready | (closed & self.in_hand(st))

    def in_hand(self, st: CoffeeState) -> torch.Tensor:
        """(N, 2) each object held by both fingers or still within `hold_radius` of its TCP."""
        return st.held | (st.grip_distance < self.cfg.hold_radius)

    def load_state_dict(self, d: dict) -> None:
        # checkpoints from before state_bank_fraction: every episode began as the config says
        super().load_state_dict({"bank_start": torch.full_like(self.bank_start, self.bank is not None), **d})
        self._grip_stale[:] = True

    # -- observation ------------------------------------------------------------------------
    def observe(self) -> torch.Tensor:
        # What `evaluate` observed this step if the worlds have not changed since, else a fresh read.
        gen, obs = self._evaluated
        return obs if gen == self.backend.generation else self._observe(self.state())

    def _observe(self, st: CoffeeState) -> torch.Tensor:
        obs = coffee_observation(st.q, st.qd, self.q_low, self.q_high, st.grasp_pos - st.grip_pos,
                                 st.obj_pose, self.cfg.obs_clip)
        if not self.cfg.observe_stage:
            return obs
        stage = self.progress.stage_reached.clamp(max=NUM_STAGES - 1)
        return torch.cat([obs, torch.nn.functional.one_hot(stage, NUM_STAGES).to(obs.dtype)], 1)

    # -- success and failure ----------------------------------------------------------------
    def state(self) -> CoffeeState:
        return self.reader.read(self.last_actions)

    def failures(self, st: CoffeeState) -> dict[str, torch.Tensor]:
        """(N,) bool per failure of `terminations.FAILURES`."""
        return {t.name: t.fn(self, st) for t in terminations.FAILURES}

    def evaluate(self) -> StepResult:
        b = self.backend
        score = self._score_compiled or self._score
        with torch.no_grad():  # one grad mode: the compiled graph guards on it
            res, obs = score(b.qpos, b.qvel, b.site_xpos, b.site_xmat, b.sensordata, b.time, self.last_actions)
        self._evaluated = (b.generation, obs)  # observe() after this step returns it
        return res

    def _score(self, qpos, qvel, site_xpos, site_xmat, sensordata, time, actions) -> tuple[StepResult, torch.Tensor]:
        """The step's results and observation from the backend's buffers. With `compiled` this is
        the compiled graph: every input that changes per step is a tensor (a changing Python number,
        such as the backend's generation counter, would recompile it every step)."""
        st = self.reader.read(actions, StateBuffers(qpos, qvel, site_xpos, site_xmat, sensordata, time))
        res = self._evaluate(st)
        return res, self._observe(st)

    def _evaluate(self, st: CoffeeState) -> StepResult:
        n, c, prog = self.backend.num_envs, self.cfg, self.progress
        fails = self.failures(st)
        self.time_seen.copy_(st.buffers.time)
        failure = torch.stack(list(fails.values()), 1).any(1)
        # The stage each env works on: fixed for a stage task, the next one to do for the full task.
        full = c.stage == "full"
        stage = prog.stage_reached.clamp(max=2) if full else torch.full_like(prog.stage_reached, STAGES[c.stage])
        need = {STAGES[c.stage]} if not full else {0, 1, 2}
        extras = {}
        now = torch.zeros(n, dtype=torch.bool, device=self.device)
        if 0 in need:
            # per arm: its own object held and lifted (the wait rule's sub-goal). Only while stage 1
            # is worked on: later stages lower the objects on purpose, and a stale sub-goal would
            # freeze an arm under the wait rule of a chained policy.
            lifted = success.arm_lifted_and_held(st, c.lift_height, c.hold_radius) & ~failure[:, None]
            extras["grasp_lift_now"] = lifted.all(1)
            extras["subgoal"] = lifted & (stage == 0)[:, None]
            # per arm: its own object held by both fingers (the paper's wait-training grasp phases)
            extras["grasped"] = st.held & ~failure[:, None] & (stage == 0)[:, None]
            now = torch.where(stage == 0, extras["grasp_lift_now"], now)
        if need & {1, 2}:
            extras["insert_now"] = success.inserted(st, c.insert_depth, c.upright_deg) & ~failure
            if 1 in need:  # insert's success also needs the arms apart; stirring (below) does not
                done_now = extras["insert_now"] & success.arms_clear(st, c.insert_clearance)
                now = torch.where(stage == 1, done_now, now)
        held_long = prog.hold(now & (stage < 2), c.success_hold_steps)
        done = held_long
        # Reward context (before stage_reached advances: this step pays for the stage worked on).
        ctx = {"fall": torch.stack([fails[k] for k in terminations.FALL_FAILURES]).any(0)}
        if 2 in need:
            stirring = extras["insert_now"] & (st.spoon_cup_force < c.stir_max_force) & (stage == 2)
            kept, swept = stirring & prog.was_stirring, prog.stir_angle.abs()
            extras["stir_turns"] = prog.stir(st, stirring)
            ctx["stir_delta"] = torch.where(kept, prog.stir_angle.abs() - swept, 0.0)
            ctx["stir_turns"] = extras["stir_turns"]
            done = torch.where(stage == 2, extras["stir_turns"] >= c.stir_turns, held_long)
        reward_stage = torch.where(prog.stage_reached >= 3, 3, stage) if full else stage
        terms, per_arm, total = reward_table.stage_rewards(st, c, reward_stage, ctx, stages=sorted(need), offset=full,
                                                      split_arms=c.group_rewards)
        if per_arm is not None:
            extras["group_reward"] = per_arm.float()  # (N, 2) in action_groups order
        if full:
            done &= prog.stage_reached < 3
            prog.streak = torch.where(done, 0, prog.streak)  # the next stage starts counting afresh
            prog.stage_reached = prog.stage_reached + done.long()
            succeeded = prog.stage_reached >= 3
        else:
            prog.stage_reached = torch.where(done, STAGES[c.stage] + 1, prog.stage_reached)
            succeeded = prog.stage_reached > STAGES[c.stage]
        terminated = failure | succeeded if c.terminate_on_success else failure
        truncated = succeeded if c.truncate_on_success else None
        reward = total.float()
        if c.gripper == "auto":
            self._grip_ready = self._gripper_ready(st)
            self._grip_stale.zero_()
        if self.bank is not None and c.state_bank_fraction < 1:
            # starts along expert episodes mixed with the task's own: learners leave these out of
            # success rates (a stage that starts from its bank alone has no other episodes to count)
            extras["bank_start"] = self.bank_start.clone()
        extras.update({"failure": failure, "stage_reached": prog.stage_reached.clone(),
                       **{f"failure/{k}": v for k, v in fails.items()}})
        return StepResult(reward=reward, terminated=terminated, success=succeeded, terms=terms, extras=extras,
                          truncated=truncated)
