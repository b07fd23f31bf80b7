"""A one-line progress bar for training runs (frames, frames/s, updates/s, ETA, return, losses).

``Progress(total_frames, stream)`` redraws one line in place (``\\r``) on a terminal and is
silent elsewhere (CI logs keep only the summary lines); ``print`` writes a summary line above
the bar. Rates are measured over the last ``window`` updates of the bar (not from the start), so
compilation and the reports' diagnostics fade out of the rates and the ETA.
"""

from __future__ import annotations

import collections
import math
import sys
import time
from typing import TextIO


def format_duration(seconds: float) -> str:
    """``"1:02:03"`` (h:mm:ss) or ``"4:05"`` (m:ss); ``"?"`` if unknown."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = round(seconds)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def render(
    frames: int,
    total: int,
    fps: float,
    ups: float,
    eta_s: float,
    fields: dict[str, float | str],
    width: int = 20,
) -> str:
    """The bar's text: ``[#####...] frames/total  fps  upd/s  ETA  name value ...`` (a text
    value is shown as it is); before a rate is known (the first chunk, which compiles),
    ``ETA compiling``."""
    frac = min(1.0, frames / total) if total else 1.0
    filled = int(frac * width)
    bar = "#" * filled + "." * (width - filled)
    rate = lambda x, unit, digits: f"{x:,.{digits}f} {unit}" if math.isfinite(x) else f"- {unit}"  # noqa: E731
    parts = [
        f"[{bar}] {frames:,}/{total:,} frames",
        rate(fps, "fps", 1),
        rate(ups, "upd/s", 2),
        f"ETA {format_duration(eta_s) if math.isfinite(eta_s) else 'compiling'}",
    ]
    for k, v in fields.items():
        if isinstance(v, str):
            parts.append(f"{k} {v}")
        elif v is not None and math.isfinite(v):
            parts.append(f"{k} {v:.4g}")
    return "  ".join(parts)


def time_left(chunk_seconds: list[float], chunks_left: int) -> float:
    """Seconds that ``chunks_left`` more chunks take at the mean of ``chunk_seconds`` (each
    chunk's seconds with its share of reports, less compilation), leaving out the first chunk
    once there are others (it runs once: first calls, allocation); NaN before any."""
    timed = chunk_seconds[1:] or chunk_seconds
    if not timed:
        return math.nan
    return chunks_left * sum(timed) / len(timed)


class Progress:
    """The bar of one run; ``enabled`` defaults to whether ``stream`` is a terminal."""

    def __init__(
        self,
        total_frames: int,
        stream: TextIO | None = None,
        enabled: bool | None = None,
        clock=time.perf_counter,
        window: int = 20,
    ) -> None:
        self.total = total_frames
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", lambda: False)
        self.enabled = isatty() if enabled is None else enabled
        self._clock = clock
        self._marks: collections.deque = collections.deque(maxlen=window + 1)  # (t, frames, upd)
        self._line = ""

    def rates(self) -> tuple[float, float, float]:
        """``(frames/s, updates/s, ETA s)`` over the marks kept (NaN before two marks)."""
        if len(self._marks) < 2:
            return math.nan, math.nan, math.nan
        (t0, f0, u0), (t1, f1, u1) = self._marks[0], self._marks[-1]
        if t1 <= t0 or f1 <= f0:
            return math.nan, math.nan, math.nan
        fps = (f1 - f0) / (t1 - t0)
        return fps, (u1 - u0) / (t1 - t0), (self.total - f1) / fps

    def update(self, frames: int, updates: int, fields: dict[str, float | str]) -> str:
        """Records a mark and redraws the bar."""
        self._marks.append((self._clock(), frames, updates))
        fps, ups, eta = self.rates()
        self._line = render(frames, self.total, fps, ups, eta, fields)
        if self.enabled:
            self.stream.write("\r\x1b[K" + self._line)
            self.stream.flush()
        return self._line

    def print(self, text: str, file: TextIO | None = None) -> None:
        """Prints ``text`` (to stdout by default) above the bar, then redraws the bar."""
        if self.enabled:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
        print(text, file=file or sys.stdout, flush=True)
        if self.enabled and self._line:
            self.stream.write(self._line)
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._line:
            self.stream.write("\n")
            self.stream.flush()
        self._line = ""
