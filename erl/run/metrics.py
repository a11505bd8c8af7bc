"""Per-iteration metrics as one wide CSV table (a TorchRL ``Logger``).

TorchRL's own ``CSVLogger`` writes one file per scalar; for sweeps and plots one row
per iteration with a column per tag is handier, so this logger buffers the scalars of
an iteration and rewrites ``metrics.csv`` atomically (temp file + rename) when the
iteration changes or on :meth:`flush`. A killed run therefore leaves a complete file,
and :meth:`truncate` drops rows past a checkpoint before a resumed run continues.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path

from torch import Tensor
from torchrl.record.loggers import Logger

__all__ = ["MetricsLogger", "read_metrics"]

STEP_COLUMN = "iteration"


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``metrics.csv`` as dicts of floats (empty cells become NaN)."""
    rows = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        for row in reader:
            if None in row:  # more cells than the header names
                raise ValueError(f"{path}, line {reader.line_num}: {len(row) - 1 + len(row[None])} cells but the header "
                                 f"names {len(reader.fieldnames)} columns; the file is not a metrics.csv erl wrote")
            try:
                rows.append({k: (float(v) if v not in ("", None) else math.nan) for k, v in row.items()})
            except ValueError:
                bad = next(k for k, v in row.items() if v not in ("", None) and not _is_float(v))
                raise ValueError(f"{path}, line {reader.line_num}, column {bad!r}: {row[bad]!r} is not a number; "
                                 "metrics.csv holds numbers or empty cells only") from None
    return rows


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class MetricsLogger(Logger):
    """Wide CSV of scalars, one row per ``step`` (the training iteration).

    Args:
        run_dir: directory of the run (created).
        filename: CSV file name inside ``run_dir``.
        exp_name: TorchRL experiment name.

    Examples:
        >>> logger = MetricsLogger("/tmp/erl_example")  # doctest: +SKIP
        >>> logger.log_scalar("train/success_rate", 0.5, step=0)  # doctest: +SKIP
        >>> logger.flush()  # doctest: +SKIP
    """

    def __init__(self, run_dir: str | Path, filename: str = "metrics.csv", exp_name: str = "erl", **_unused):
        self.path = Path(run_dir) / filename
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rows: dict[int, dict[str, float]] = {}
        self._columns: list[str] = [STEP_COLUMN]
        if self.path.exists():  # continue an existing table (resume); see truncate()
            try:
                rows = read_metrics(self.path)
            except (ValueError, UnicodeDecodeError, csv.Error) as err:
                raise ValueError(f"cannot continue {self.path}: {err}; pass resume=false to start the run over") from None
            if rows and STEP_COLUMN not in rows[0]:
                raise ValueError(f"cannot continue {self.path}: it has no {STEP_COLUMN!r} column (columns: "
                                 f"{sorted(rows[0])}); pass resume=false to start the run over")
            for row in rows:
                if math.isnan(row[STEP_COLUMN]):
                    raise ValueError(f"cannot continue {self.path}: a row has no {STEP_COLUMN!r}; "
                                     "pass resume=false to start the run over")
                step = int(row[STEP_COLUMN])
                self._rows[step] = {k: v for k, v in row.items() if k != STEP_COLUMN and not math.isnan(v)}
                for k in row:
                    if k not in self._columns:
                        self._columns.append(k)
        self._dirty = False
        super().__init__(exp_name=exp_name, log_dir=str(self.path.parent))

    def _create_experiment(self):
        return None

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if step is None:
            step = max(self._rows) if self._rows else 0
        if isinstance(value, Tensor):
            value = value.item()
        step = int(step)
        if self._dirty and self._rows and step > max(self._rows):
            self._write()  # the previous iteration is complete
        self._rows.setdefault(step, {})[name] = float(value)
        if name not in self._columns:
            self._columns.append(name)
        self._dirty = True

    def truncate(self, num_iterations: int) -> None:
        """Keep only rows with ``iteration < num_iterations`` (resume from a checkpoint)."""
        self._rows = {k: v for k, v in self._rows.items() if k < num_iterations}
        self._write()

    @property
    def rows(self) -> list[dict[str, float]]:
        """The table so far, sorted by iteration."""
        return [{STEP_COLUMN: k, **self._rows[k]} for k in sorted(self._rows)]

    def _write(self) -> None:
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self._columns, restval="")
            writer.writeheader()
            for row in self.rows:
                writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
        os.replace(tmp, self.path)
        self._dirty = False

    def flush(self, timeout: float | None = None) -> None:
        if self._dirty:
            self._write()

    def shutdown(self, timeout: float | None = None) -> None:
        self.flush()
        self._service_shutdown = True

    def log_video(self, name: str, video, step: int | None = None, **kwargs) -> None:
        pass  # scalars only

    def log_hparams(self, cfg) -> None:
        pass  # the trainer writes the resolved config next to the table

    def log_histogram(self, name: str, data: Sequence, **kwargs) -> None:
        pass

    def __repr__(self) -> str:
        return f"MetricsLogger(path={str(self.path)!r}, rows={len(self._rows)})"
