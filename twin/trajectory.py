"""The slot-by-slot record of a run: every state, input, power flow, price and cost, as flat columns.

Column names say their units; per-zone columns are ``<name>.<zone>`` (e.g. ``zone_temperature_c.z4``).
Written as CSV or Parquet with the run's metadata (JSON) beside it, enough for anyone to recompute the
power balance and every KPI.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["Trajectory", "TrajectoryRecorder"]


class Trajectory:
    """Columns of equal length plus metadata (scenario, controller, zone names, slot length, sizes)."""

    def __init__(self, columns: dict[str, np.ndarray], meta: dict):
        self.columns = columns
        self.meta = meta

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]

    @property
    def zone_names(self) -> list[str]:
        return list(self.meta["zone_names"])

    def zones(self, name: str) -> np.ndarray:
        """Per-zone columns ``name.<zone>`` stacked into (slots, n)."""
        return np.stack([self.columns[f"{name}.{z}"] for z in self.zone_names], axis=1)

    def to_frame(self):
        import pandas as pd

        return pd.DataFrame(self.columns)

    def save(self, path: str | Path) -> Path:
        """Write ``.csv`` or ``.parquet`` (by suffix) and ``<path>.meta.json``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        df = self.to_frame()
        if path.suffix == ".parquet":
            df.to_parquet(path, index=False)
        elif path.suffix == ".csv":
            df.to_csv(path, index=False, float_format="%.9g")
        else:
            raise ValueError(f"trajectory path must end in .csv or .parquet, got {str(path)!r}")
        Path(str(path) + ".meta.json").write_text(json.dumps(self.meta, indent=2, default=str))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        import pandas as pd

        path = Path(path)
        df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        meta = json.loads(Path(str(path) + ".meta.json").read_text())
        cols = {c: df[c].to_numpy() for c in df.columns}
        return cls(cols, meta)


class TrajectoryRecorder:
    """Collects rows (dicts of scalars and per-zone arrays) and builds a :class:`Trajectory`."""

    def __init__(self, zone_names, meta: dict):
        self.zone_names = list(zone_names)
        self.meta = dict(meta, zone_names=self.zone_names)
        self.rows: list[dict] = []

    def append(self, row: dict) -> None:
        flat = {}
        n = len(self.zone_names)
        for k, v in row.items():
            a = np.asarray(v)
            if a.ndim == 1 and a.shape[0] == n and k not in ("flags",):
                for z, x in zip(self.zone_names, a, strict=True):
                    flat[f"{k}.{z}"] = x.item()
            elif a.ndim == 0:
                flat[k] = a.item()
            else:
                raise ValueError(f"trajectory column {k!r} must be a scalar or one value per zone, got shape {a.shape}")
        self.rows.append(flat)

    def build(self) -> Trajectory:
        keys: list[str] = []
        for r in self.rows:
            for k in r:
                if k not in keys:
                    keys.append(k)
        cols = {}
        for k in keys:
            vals = [r.get(k, np.nan) for r in self.rows]
            cols[k] = np.asarray(vals)
        return Trajectory(cols, self.meta)
