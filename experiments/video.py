"""Evaluation videos of a trained run: ``python -m experiments.plot RUN_DIR --video``.

:func:`record` restores the run's latest checkpoint and records one evaluation episode
(``Loop.rollout``, the policy's mean action, first seed, first environment); :func:`write_gif`
draws each step as the undelayed frame beside the frame the agent received (on delayed runs),
enlarged, over bars of the issued and the executed action (first action dimension, in [-1, 1]),
and saves an animated GIF (Pillow, which matplotlib brings).
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import numpy as np

SCALE = 3
BAR_HEIGHT = 14


def _bar(draw, top: int, width: int, value: float, colour: tuple[int, int, int], text: str):
    """A horizontal bar from the centre to ``value`` in [-1, 1] with a label."""
    mid = width // 2
    end = mid + int(np.clip(value, -1.0, 1.0) * (mid - 2))
    draw.rectangle([min(mid, end), top + 2, max(mid, end), top + BAR_HEIGHT - 2], fill=colour)
    draw.line([mid, top, mid, top + BAR_HEIGHT], fill=(90, 90, 90))
    draw.text((3, top + 1), text, fill=(230, 230, 230))


def frames(
    seen: np.ndarray,
    issued: np.ndarray,
    true: np.ndarray | None = None,
    executed: np.ndarray | None = None,
) -> list:
    """PIL images of the steps: ``seen``/``true`` uint8 ``[T, H, W, 3]``, actions ``[T, A]``."""
    from PIL import Image, ImageDraw

    T, H, W, _ = seen.shape
    panels = 1 if true is None else 2
    width, height = panels * W * SCALE, H * SCALE + 2 * BAR_HEIGHT
    out = []
    for t in range(T):
        canvas = Image.new("RGB", (width, height), (20, 20, 20))
        shown = [seen[t]] if true is None else [true[t], seen[t]]
        for i, img in enumerate(shown):
            big = Image.fromarray(np.asarray(img, np.uint8)).resize(
                (W * SCALE, H * SCALE), Image.NEAREST
            )
            canvas.paste(big, (i * W * SCALE, 0))
        draw = ImageDraw.Draw(canvas)
        if true is not None:
            draw.text((3, 2), "now", fill=(255, 255, 255))
            draw.text((W * SCALE + 3, 2), "agent sees", fill=(255, 255, 255))
        draw.text((width - 40, 2), f"t={t}", fill=(255, 255, 255))
        top = H * SCALE
        _bar(draw, top, width, float(issued[t, 0]), (80, 140, 255), "issued")
        if executed is not None:
            _bar(draw, top + BAR_HEIGHT, width, float(executed[t, 0]), (255, 150, 60), "executed")
        out.append(canvas)
    return out


def write_gif(images: list, path: pathlib.Path, fps: int = 25) -> pathlib.Path:
    """Saves PIL ``images`` as a looping GIF at ``fps`` frames per second."""
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0
    )
    return path


def record(run_dir: pathlib.Path, steps: int | None = None, seed: int = 0) -> dict:
    """One recorded evaluation episode of the run's latest checkpoint (numpy, ``[T, ...]``).

    Raises ``ValueError`` for a run without pixels or checkpoints."""
    from delayjax.checkpoint import Checkpoints
    from experiments import build, flags, rundir

    args = flags.parse_args(["--resume", str(run_dir), "--eval-every", "1", "--eval-episodes", "1"])
    if args.obs != "pixels":
        raise ValueError(f"{run_dir} trained from {args.obs} observations: a video needs pixels")
    loop, info = build.build(args, build.delay_config(args))
    ck = Checkpoints(pathlib.Path(run_dir) / "checkpoints", create=False)
    state = rundir.restore(ck, loop)[0]
    steps = info.eval_steps if steps is None else steps
    out = loop.rollout(state, info.eval_env, jax.random.key(seed), steps)
    return {k: np.asarray(v)[:, 0] for k, v in jax.device_get(out).items()}


def make(run_dir: pathlib.Path, out: pathlib.Path, steps: int | None = None) -> pathlib.Path:
    """Records and writes ``out`` (a GIF; ``steps`` default: one whole episode)."""
    rec = record(run_dir, steps)
    images = frames(rec["obs"], rec["action"], rec.get("true_obs"), rec.get("executed"))
    return write_gif(images, out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--video",
        action="store_true",
        help="also write OUT/video_<run>.gif: one evaluation episode of the latest checkpoint "
        "(pixel runs; on delayed runs the undelayed frame beside the agent's, and the issued vs "
        "executed action).",
    )
    parser.add_argument(
        "--video-steps",
        type=int,
        default=None,
        help="agent steps in the video (default: one whole episode and the delay drain).",
    )
