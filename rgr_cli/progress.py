"""Live progress of a training run: a tqdm bar with ETA and the latest success rate on a terminal, a
plain line per checkpoint otherwise (logs, CI)."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm


def _clock(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60:02d}:{rest % 60:02d}"


class Progress:
    """Progress over the run's environment steps.

    :param total: planned environment steps of the run
    :param done: steps already done (a resumed run)
    :param enabled: ``False`` prints nothing at all
    """

    def __init__(self, total: int, done: int = 0, enabled: bool = True):
        self.total, self.done = total, done
        self.enabled = enabled
        self.interactive = enabled and sys.stderr.isatty()
        self.start_time, self.start_done = time.monotonic(), done
        self.success: float | None = None
        self.stage = ""
        self.bar = (
            tqdm(total=total, initial=done, unit="step", unit_scale=True, dynamic_ncols=True, file=sys.stderr,
                 smoothing=0.05)
            if self.interactive else None
        )

    def set_stage(self, label: str) -> None:
        self.stage = label
        if self.bar is not None:
            self.bar.set_description(label)

    def advance(self, steps: int) -> None:
        self.done += steps
        if self.bar is not None:
            self.bar.update(steps)

    def set_success(self, success: float | None) -> None:
        self.success = success
        if self.bar is not None and success is not None:
            self.bar.set_postfix_str(f"SR {100 * success:.1f}%", refresh=False)

    def rate(self) -> float:
        elapsed = time.monotonic() - self.start_time
        return (self.done - self.start_done) / elapsed if elapsed > 0 else 0.0

    def line(self) -> str:
        rate = self.rate()
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        sr = "n/a" if self.success is None else f"{100 * self.success:.1f}%"
        pct = 100 * self.done / self.total if self.total else 100.0
        eta_text = _clock(eta) if eta == eta else "?"
        return (f"[{self.stage}] {self.done}/{self.total} env steps ({pct:.1f}%) | SR {sr} | "
                f"{rate:.0f} steps/s | ETA {eta_text}")

    def report(self, suffix: str = "") -> None:
        """The plain progress line, when there is no live bar."""
        if self.enabled and self.bar is None:
            print(self.line() + suffix, flush=True)

    def write(self, message: str) -> None:
        """Print a message without breaking the bar."""
        if self.bar is not None:
            self.bar.write(message, file=sys.stderr)
        else:
            print(message, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
