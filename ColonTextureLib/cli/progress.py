"""The progress a command shows on a terminal while a run computes: a bar per stage."""

from __future__ import annotations

import sys
import time


class StageProgress:
    """A bar per stage on a terminal: stage name, bar and elapsed time (nothing when piped).

    On a terminal too narrow for a bar (or reporting no width), one plain line per finished stage.
    The stage list is the CT one when the first stage is ``segment`` (a run decides its mode as it loads).
    """

    def __init__(self, enabled: bool) -> None:
        import shutil  # (imported here: --help stays fast)

        self.enabled = enabled and sys.stderr.isatty()
        self.stages: list[str] = []
        self.bar = None
        self.started = 0.0
        self.plain = shutil.get_terminal_size(fallback=(0, 0)).columns < 40

    def _label(self, stage: str) -> str:
        index = self.stages.index(stage) + 1 if stage in self.stages else 0
        return f"[{index}/{len(self.stages)}] {stage:<14}"

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        if not self.stages:
            from ..pipeline import CT_STAGES, STAGES  # (heavy: the pipeline; loaded by then, as the run started)

            self.stages = list(CT_STAGES if stage == CT_STAGES[0] else STAGES)
        if self.plain:
            if fraction <= 0.0:
                self.started = time.perf_counter()
            elif fraction >= 1.0:
                sys.stderr.write(f"{self._label(stage)} done in {time.perf_counter() - self.started:.1f} s\n")
            return
        from tqdm import tqdm  # (tqdm only when a bar is drawn)

        if fraction <= 0.0:
            self.bar = tqdm(
                total=1.0,
                desc=self._label(stage),
                file=sys.stderr,
                leave=True,
                bar_format="{desc} |{bar:24}| {elapsed}",
                ncols=60,
                mininterval=0.2,
            )
        elif self.bar is not None:
            self.bar.update(min(fraction, 1.0) - self.bar.n)
            if fraction >= 1.0:
                self.bar.close()
                self.bar = None

    def abort(self) -> None:
        """Clear the bar of a stage that failed, so the error line stands alone."""
        if self.bar is not None:
            self.bar.leave = False
            self.bar.close()
            self.bar = None


_BARS: list[StageProgress] = []  # this command's, so a failure can clear them before its error line


def progress(enabled: bool) -> StageProgress:
    """A run's progress callback, shown when ``enabled`` and stderr is a terminal."""
    bar = StageProgress(enabled)
    _BARS.append(bar)
    return bar


def abort_all() -> None:
    """Clear every bar of the command (it failed: the error line follows)."""
    for bar in _BARS:
        bar.abort()


def forget_all() -> None:
    """The command is over: its bars are no longer this process's to clear."""
    _BARS.clear()
