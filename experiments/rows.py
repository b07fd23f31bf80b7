"""The numbers of a report: the chunks' totals (:class:`Interval`), the ``metrics.jsonl`` row
(``experiments.schema``), its TensorBoard scalars and its summary line."""

from __future__ import annotations

import numpy as np

from experiments import schema
from experiments.progress import format_duration

#: Chunk metrics that are sums over the chunk (the others are means over its updates).
_SUMS = ("episodes", "return_sum", "length_sum")


class Interval:
    """Host-side totals of the chunks of one report (per-seed arrays ``[S]``)."""

    def __init__(self) -> None:
        self.sums: dict[str, np.ndarray] = {}
        self.weighted: dict[str, np.ndarray] = {}
        self.updates = None
        self.frames = 0
        self.seconds = 0.0  # wall time of the chunks, less their compilation
        self.compile_s = 0.0

    def add(self, metrics: dict, frames: int, seconds: float, compile_s: float = 0.0) -> None:
        """Adds one chunk: its metrics, frames and wall ``seconds``, of which ``compile_s``
        were compilation (kept apart, so the rates are those of the compiled programs)."""
        m = {k: np.atleast_1d(np.asarray(v, np.float64)) for k, v in metrics.items()}
        count = m.pop("updates_done")
        self.updates = count if self.updates is None else self.updates + count
        for k, v in m.items():
            table, v = (self.sums, v) if k in _SUMS else (self.weighted, v * count)
            table[k] = v if k not in table else table[k] + v
        self.frames += frames
        self.seconds += max(seconds - compile_s, 0.0)
        self.compile_s += compile_s

    def means(self) -> dict[str, np.ndarray]:
        """Training metrics: means over the interval's updates (none before training)."""
        if self.updates is None or np.max(self.updates) == 0:
            return {}
        n = np.maximum(self.updates, 1.0)
        return {k: v / n for k, v in self.weighted.items()}

    def to_json(self) -> dict:
        """The totals as JSON (saved with a checkpoint taken in the middle of a report)."""
        listed = lambda d: {k: np.asarray(v).tolist() for k, v in d.items()}  # noqa: E731
        updates = None if self.updates is None else np.asarray(self.updates).tolist()
        return dict(sums=listed(self.sums), weighted=listed(self.weighted), updates=updates,
                    frames=self.frames, seconds=self.seconds, compile_s=self.compile_s)  # fmt: skip

    @classmethod
    def from_json(cls, data: dict | None) -> Interval:
        out = cls()
        if data:
            out.sums = {k: np.asarray(v, np.float64) for k, v in data["sums"].items()}
            out.weighted = {k: np.asarray(v, np.float64) for k, v in data["weighted"].items()}
            if data["updates"] is not None:
                out.updates = np.asarray(data["updates"], np.float64)
            out.frames, out.seconds = data["frames"], data["seconds"]
            out.compile_s = data.get("compile_s", 0.0)
        return out


def latest_returns(carried: np.ndarray, interval: Interval) -> np.ndarray:
    """``[S]``: each seed's mean return of the training episodes finished in ``interval``, or,
    for a seed where none finished, its ``carried`` value (NaN: none has finished yet)."""
    if "episodes" not in interval.sums:
        return carried
    episodes = interval.sums["episodes"]
    mean = interval.sums["return_sum"] / np.maximum(episodes, 1.0)
    return np.where(episodes > 0, mean, carried)


def running_returns(
    episode_return: np.ndarray, episode_length: np.ndarray, steps_per_episode: int
) -> np.ndarray:
    """``[S]``: the return so far of the episodes in progress (``[N]`` or ``[S, N]``, the
    loop state's running totals), each scaled to a whole episode of ``steps_per_episode``
    agent steps, mean over envs."""
    ret = np.asarray(episode_return, np.float64)
    length = np.maximum(np.asarray(episode_length, np.float64), 1.0)
    return np.atleast_1d((ret / length * steps_per_episode).mean(-1))


def return_fields(latest: np.ndarray | None, running: np.ndarray | None, seeds: int) -> dict:
    """``latest_return`` (``None`` while a seed has finished no episode) and ``running_return``
    of a metrics row, from ``[S]`` arrays (a field whose array is ``None`` is left out)."""
    per_seed = lambda x: [float(v) for v in np.broadcast_to(np.asarray(x), (seeds,))]  # noqa: E731
    out = {}
    if latest is not None:
        out["latest_return"] = per_seed(latest) if np.isfinite(latest).all() else None
    if running is not None:
        out["running_return"] = per_seed(running)
    return out


def report_row(
    interval: Interval,
    frames: int,
    updates: int,
    elapsed: float,
    seeds: int,
    diag: dict,
    evaluation: np.ndarray | None,
    latest: np.ndarray | None = None,
    running: np.ndarray | None = None,
) -> dict:
    """The ``metrics.jsonl`` row of a report (``experiments.schema``); ``latest`` and
    ``running`` (``[S]``, of :func:`latest_returns` and :func:`running_returns`) give
    ``latest_return`` (null while a seed has none) and ``running_return``."""
    episodes = interval.sums["episodes"]
    per_seed = lambda x: [float(v) for v in np.broadcast_to(np.asarray(x), (seeds,))]  # noqa: E731
    row = dict(
        schema=schema.SCHEMA_VERSION,
        frames=int(frames),
        updates=int(updates),
        elapsed_s=float(elapsed),
        fps=interval.frames * seeds / max(interval.seconds, 1e-9),
        ups=float(np.mean(interval.updates)) / max(interval.seconds, 1e-9),
        compile_s=float(interval.compile_s),
        train_return=(
            per_seed(interval.sums["return_sum"] / episodes) if episodes.min() > 0 else None
        ),
        episodes=per_seed(episodes),
        updates_done=per_seed(interval.updates),
    )
    row.update(return_fields(latest, running, seeds))
    row.update({k: per_seed(v) for k, v in sorted(interval.means().items())})
    row.update({k: per_seed(v) for k, v in sorted(diag.items())})
    if evaluation is not None:
        row["eval_return"] = per_seed(np.asarray(evaluation, np.float64).mean(-1))
    return row


#: TensorBoard tag groups of the per-seed fields (the rest go under ``train/``).
_TB_GROUPS = {
    "return": ("train_return", "latest_return", "running_return", "eval_return", "episodes"),
    "dynamics": ("dyn_loss", "rep_loss", "kl", "pred_kl_1", "pred_kl_d", "pred_h_1", "pred_h_d"),
    "gradients": ("grad_var", "grad_norm"),
}


def tensorboard_scalars(row: dict) -> dict[str, float]:
    """``group/field`` -> mean over seeds, for the numeric fields of a metrics row."""
    group = {k: g for g, keys in _TB_GROUPS.items() for k in keys}
    out = {"speed/fps": row["fps"], "speed/ups": row["ups"]}
    for k, v in row.items():
        if isinstance(v, list):
            out[f"{group.get(k, 'train')}/{k}"] = float(np.mean(v))
    return out


def shown_return(row: dict) -> str:
    """The return a summary line and the progress bar show: the mean over seeds of
    ``latest_return``, or, before every seed has finished an episode, ``~`` and that of
    ``running_return`` (rows without either: ``train_return``, or ``-``)."""
    for key, mark in (("latest_return", ""), ("running_return", "~"), ("train_return", "")):
        if row.get(key) is not None:
            return f"{mark}{float(np.mean(row[key])):.1f}"
    return "-"


def legend(steps_per_episode: int) -> str:
    """The line above the first summary line that says what its columns are."""
    return (
        "legend: return = mean return of the latest finished training episodes (mean over "
        "seeds), kept until the next ones end; a ~ before it: no episode has ended yet, so it "
        "is the return so far of the episodes in progress, scaled to a whole episode "
        f"({steps_per_episode} agent steps); eval = evaluation return (mean action), where one "
        "ran; left = time left at the rate measured so far, compilation excluded."
    )


def summary_line(row: dict, diag_steps: int, left_s: float | None = None) -> str:
    """The report's line: frames, return (:func:`shown_return`), rates, losses, times
    (``left_s``: seconds left, if known), diagnostics and evaluation."""
    mean = lambda k: float(np.mean(row[k]))  # noqa: E731
    ret = f"{shown_return(row):>8}"
    losses = "loss         -  dyn      -  rec        -"
    if "dyn_loss" in row:
        losses = (
            f"loss {mean('loss'):9.3f}  dyn {mean('dyn_loss'):6.3f}  rec {mean('rec_loss'):8.3f}"
        )
    elif "critic_loss" in row:
        losses = (
            f"loss {mean('loss'):9.3f}  critic {mean('critic_loss'):8.3f}  "
            f"alpha {mean('alpha'):7.4f}"
        )
    elif "belief_loss" in row:
        losses = (
            f"loss {mean('loss'):9.3f}  value {mean('value_loss'):8.3f}  "
            f"belief {mean('belief_loss'):8.3f}"
        )
    text = (
        f"frames {row['frames']:>9,}  return {ret}  updates {row['updates']:>6}  "
        f"fps {row['fps']:7.1f}  upd/s {row['ups']:6.2f}  {losses}  "
        f"elapsed {row['elapsed_s']:7.1f}s"
    )
    if row.get("compile_s", 0.0) >= 0.05:
        text += f" (compile {row['compile_s']:.1f}s)"
    if left_s is not None:
        text += f"  left {format_duration(left_s)}"
    if "grad_var" in row:
        text += (
            f"  kl1 {mean('pred_kl_1'):6.3f}  kl{diag_steps} {mean('pred_kl_d'):6.3f}  "
            f"gvar {mean('grad_var'):9.3g}"
        )
    if "eval_return" in row:
        text += f"  eval {mean('eval_return'):8.1f}"
    return text


#: The loss the progress bar shows beside the total: DreamerV3's dynamics loss, else the
#: critic's (SAC agents) or the belief's (D-TRPO).
SHOWN_LOSSES = ("dyn", "critic", "belief")


def non_finite(metrics: dict) -> list[str]:
    """``"name (seeds [..])"`` for every loss that is NaN or infinite."""
    bad = []
    for k, v in sorted(metrics.items()):
        v = np.atleast_1d(np.asarray(v))
        if k.endswith("loss") and not np.isfinite(v).all():
            bad.append(f"{k} (seeds {np.flatnonzero(~np.isfinite(v)).tolist()})")
    return bad
