"""`mixline play`: roll out a policy in one env and write a video (mp4 or GIF)."""
from __future__ import annotations

import argparse
from pathlib import Path

from mixline.config import ConfigError
from mixline.report.video import FRAME_SKIP


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "play", help="roll out a policy and record a video",
        description="Runs one env with a trained policy (deterministic, with the env config it was trained "
                    "with, as `mixline eval` runs it) or with --random actions, and writes an mp4 (or a GIF "
                    "when --out ends in .gif). An episode that ends is reset and play goes on.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("checkpoint", nargs="?", default=None,
                   help="a policy checkpoint or run folder (PPO stage policy or offline whole-task policy)")
    p.add_argument("--task", default=None, help="registered task name (default: the policy's own; random: "
                                                "coffee/grasp_lift)")
    p.add_argument("--random", action="store_true", help="uniform random actions in [-1, 1] instead of a policy")
    p.add_argument("--state-bank", default=None, help="insert/stir: start states (default as for mixline eval)")
    p.add_argument("--steps", type=int, default=None,
                   help="control steps to run (default: one episode of the task; random: 180)")
    p.add_argument("--out", required=True, help="video file (.mp4 or .gif)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default="front", help="camera name in the scene")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--screenshot", default=None, help="also save the first frame (state after reset) as PNG")
    p.set_defaults(run=run)


def run(args) -> int:
    if bool(args.random) == bool(args.checkpoint):
        raise ConfigError("play takes a CHECKPOINT (a trained policy) or --random, not both or neither")
    out = Path(args.out)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"--out must end in .mp4 or .gif, got '{out.name}'")
    if args.steps is not None and args.steps <= 0:
        raise ConfigError(f"--steps must be positive, got {args.steps}")

    import imageio.v2 as imageio
    import torch
    from tqdm import tqdm

    from mixline.envs.registry import make_env
    from mixline.sim.render import Renderer, RenderUnavailable

    if args.checkpoint:
        from mixline.train.actor import LoadedPolicy
        from mixline.workflows.evaluate import eval_env_config
        torch.set_num_threads(1)
        loaded = LoadedPolicy(args.checkpoint)
        task = args.task or loaded.task
        env = make_env(task, num_envs=1, seed=args.seed, **eval_env_config(loaded, task, {}, args.state_bank))
        try:
            actor = loaded.actor(env)
        except ConfigError:
            env.close()
            raise
        act = actor.act
    else:
        task = args.task or "coffee/grasp_lift"
        env = make_env(task, num_envs=1, seed=args.seed)
        gen = torch.Generator().manual_seed(args.seed)
        act = lambda: torch.rand((1, env.action_dim), generator=gen) * 2 - 1
    steps = args.steps or (env.episode_length if args.checkpoint else 180)
    b = env.backend
    fps = 1.0 / (b.model.opt.timestep * b.substeps * FRAME_SKIP)
    renderer = Renderer()

    def frame():
        try:
            return renderer.render(env, 0, args.camera, args.width, args.height)
        except (RenderUnavailable, ValueError) as err:  # no GL, bad camera or size: user errors
            raise ConfigError(str(err)) from err

    try:
        env.reset()
        first = frame()  # fail before creating any file
        out.parent.mkdir(parents=True, exist_ok=True)
        if out.suffix.lower() == ".gif":
            writer = imageio.get_writer(out, duration=1000.0 / fps, loop=0)  # pillow: duration in ms
        else:  # macro_block_size=2: libx264/yuv420p only needs even sizes
            writer = imageio.get_writer(out, fps=fps, codec="libx264", quality=8, macro_block_size=2)
        try:
            for t in tqdm(range(steps), desc=f"play {task}", unit="step"):
                if t % FRAME_SKIP == 0:
                    writer.append_data(first if t == 0 else frame())
                env.step(act())
        except BaseException:
            writer.close()
            out.unlink(missing_ok=True)  # no truncated videos
            raise
        writer.close()
    finally:
        renderer.close()
        env.close()
    if args.screenshot:
        shot = Path(args.screenshot)
        shot.parent.mkdir(parents=True, exist_ok=True)
        imageio.imwrite(shot, first)
    print(out)
    return 0
