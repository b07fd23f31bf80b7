"""``python -m experiments.train --task finger_spin``: train DreamerV3 on a DeepMind Control task.

Builds the MJX environment (batched, auto-resetting, pixels rendered on the device), the agent
and the jitted collect-and-train loop (``delayjax.training.Loop``), then runs it chunk by chunk;
the host only prints a summary line per report and appends it to ``metrics.jsonl`` in the run
directory (``--logdir``, by default a new ``runs/<task>-<method>-<date>-<time>``). ``--method
oracle`` is DreamerV3 on the undelayed task; ``dreamer``, ``extended``, ``latent`` and
``expected`` (the paper's) run on the task wrapped in ``delays.DelayedEnv`` with the
``--obs-delay``/``--action-delay`` laws (``delayjax.dreamer.delayed``); ``memoryless``, ``dcac``
and ``dtrpo`` are the model-free baselines. Every report also measures the dynamics diagnostics
(prediction errors, world-model gradient variance); every ``--eval-every`` reports, evaluation
episodes with the policy's mean action, and the run ends with a score line beside a random
policy's return.

This module is only the command line: the flags are parsed and checked (``experiments.flags``)
before JAX is imported, so a bad flag is refused at once; the job itself is
``experiments.job``.
"""

from __future__ import annotations

import os
import sys

from experiments import flags, runtime


def main(argv: list[str] | None = None) -> int:
    """The exit code: 0 done (or nothing to do), 1 a non-finite loss, 2 a bad flag, run
    directory or checkpoint, 130 interrupted."""
    try:
        args = flags.parse_args(argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.resume is not None and flags.finished(args.resume):
        print(
            f"{args.resume} is a finished run ({args.frames:,} frames; its 'done' marker): "
            "nothing to do. Its logs are untouched; start a new run to train further."
        )
        return 0
    if args.logdir is None and not (args.no_logdir or args.dry_run):
        args = args.replace(logdir=flags.default_logdir(args))
    try:
        runtime.quiet_logs(args.verbose)
        runtime.compilation_cache(runtime.cache_dir(args.compilation_cache))
        from experiments import job  # JAX, MuJoCo and flax load here, after the checks

        return job.main(args, argv)
    except KeyboardInterrupt:  # before the job's own signal handlers were installed
        print("\ninterrupted before training started: nothing saved.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # Leave without JAX's client teardown, which can take a minute after a long run; every
    # file of the run is closed and flushed by now.
    os._exit(code)
