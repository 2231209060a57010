"""One tqdm bar per stage of a long job: ``progress(stage, done, total)`` callbacks."""

from __future__ import annotations


class StageBars:
    """``bars(stage, done, total)`` shows `stage`'s bar (closing the previous stage's); units are
    runs, or `units[stage]` when given. ``bars.close()`` at the end."""

    def __init__(self, units: dict[str, str] | None = None):
        self.units = units or {}
        self.bars: dict = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        from tqdm import tqdm

        bar = self.bars.get(stage)
        if bar is None:
            self.close()
            bar = self.bars[stage] = tqdm(total=total, desc=stage,
                                          unit=self.units.get(stage, "run"), leave=False)
        bar.update(done - bar.n)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
