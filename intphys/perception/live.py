"""Training curves with dvclive, consistent with the checkpoint after a resume."""

from __future__ import annotations

import csv
from pathlib import Path


def truncate_curves(live_dir: Path, step: int) -> None:
    """Drop the rows logged after ``step``: a run interrupted between checkpoints
    logged steps that the resumed run will log again."""
    for tsv in (live_dir / "plots" / "metrics").rglob("*.tsv"):
        with open(tsv, newline="") as f:
            rows = list(csv.reader(f, delimiter="\t"))
        if not rows:
            continue
        kept = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= step]
        with open(tsv, "w", newline="") as f:
            csv.writer(f, delimiter="\t", lineterminator="\n").writerows(kept)


class TrainingLog:
    """``log(step, {name: value})`` into dvclive's TSV curves (``dvc plots show``)."""

    def __init__(self, live_dir: str | Path, resume_step: int) -> None:
        from dvclive import Live

        self.dir = Path(live_dir)
        resume = resume_step > 0 and self.dir.exists()
        if resume:
            truncate_curves(self.dir, resume_step)
        self.live = Live(str(self.dir), resume=resume, dvcyaml=False, save_dvc_exp=False, report=None)

    def log(self, step: int, row: dict[str, float]) -> None:
        self.live.step = step
        for name, value in row.items():
            self.live.log_metric(name, value)
        self.live.next_step()

    def close(self) -> None:
        self.live.end()
