"""Per-step record tables that hold bounded memory: kept in memory, or streamed to disk.

A :class:`RecordTable` collects column blocks (one dict of equal-length arrays per step).
In memory it concatenates them on demand, as a run always did. Given a directory it writes
every ``chunk_steps`` blocks as one parquet part ``<dir>/<name>.parts/part-NNNNN.parquet``
(atomically), so a long run holds at most one chunk in memory and a crash loses at most
one chunk; :meth:`RecordTable.finish` then merges the parts, in order and one part at a
time, into ``<dir>/<name>.parquet`` and removes them. Until then the parts are readable on
their own (``pandas.read_parquet(<dir>/<name>.parts)``).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from charsim import io

Block = dict[str, np.ndarray]

CHUNK_STEPS = 500
"""Default number of step blocks per parquet part [steps] (50 s at 0.1 s steps)."""
READ_BATCH = 65536
"""Rows :meth:`RecordTable.read` takes from a file at a time."""


class RecordTable:
    """One table of a run (``steps``, ``estimates``...), appended block by block.

    Args:
        name: the table's file stem.
        directory: stream parts into this directory; ``None`` keeps everything in memory.
        chunk_steps: blocks per part when streaming [steps].
        columns: column names of the empty table (when nothing was appended).
    """

    def __init__(self, name: str, directory: str | Path | None = None,
                 chunk_steps: int = CHUNK_STEPS, columns: list[str] | None = None) -> None:
        if chunk_steps < 1:
            raise ValueError(f"chunk_steps={chunk_steps}; need >= 1")
        self.name = name
        self.directory = Path(directory) if directory is not None else None
        self.chunk_steps = int(chunk_steps)
        self.columns = list(columns) if columns is not None else None
        self._blocks: list[Block] = []
        self._parts = 0
        self._merged: Path | None = None
        self.rows = 0

    @property
    def parts_dir(self) -> Path | None:
        return self.directory / f"{self.name}.parts" if self.directory is not None else None

    def append(self, block: Block) -> None:
        """Add one block (a dict of equal-length arrays); streams a part when one is full."""
        self._blocks.append(block)
        self.rows += len(next(iter(block.values()))) if block else 0
        if len(self._blocks) >= self.chunk_steps:
            if self.directory is not None:
                self.flush()
            else:  # in memory: one block per chunk (a block's own overhead is not per row)
                self._blocks = [{c: np.concatenate([b[c] for b in self._blocks])
                                 for c in self._blocks[0]}]

    def _concat(self, blocks: list[Block]) -> pd.DataFrame:
        if not blocks:
            return pd.DataFrame(columns=self.columns) if self.columns else pd.DataFrame()
        return pd.DataFrame({c: np.concatenate([b[c] for b in blocks]) for c in blocks[0]})

    def flush(self) -> None:
        """Write the blocks held in memory as the next part (streaming tables only)."""
        if self.directory is None or not self._blocks:
            return
        parts = self.parts_dir
        assert parts is not None
        parts.mkdir(parents=True, exist_ok=True)
        io.write_parquet(parts / f"part-{self._parts:05d}.parquet", self._concat(self._blocks))
        self._parts += 1
        self._blocks = []

    def frame(self) -> pd.DataFrame:
        """The whole table (parts on disk, then what is in memory)."""
        if self._merged is not None:
            return pd.read_parquet(self._merged)
        if self._parts == 0:
            return self._concat(self._blocks)
        assert self.parts_dir is not None
        frames = [pd.read_parquet(p) for p in sorted(self.parts_dir.glob("part-*.parquet"))]
        if self._blocks:
            frames.append(self._concat(self._blocks))
        return pd.concat(frames, ignore_index=True)

    def read(self, columns: list[str] | None = None,
             where: tuple[str, list[Any]] | None = None) -> pd.DataFrame:
        """Some of the table: ``columns`` (default all) of the rows whose column
        ``where[0]`` holds one of the values ``where[1]``, in order. Read in batches of
        :data:`READ_BATCH` rows, so it holds only the rows it returns (:meth:`frame` holds
        the whole table)."""
        def none() -> pd.DataFrame:
            empty = self._concat([])
            return empty if columns is None else empty.reindex(columns=columns)

        if where is not None and not len(where[1]):  # no value asked for: no row
            return none()
        files = ([self._merged] if self._merged is not None else
                 sorted(self.parts_dir.glob("part-*.parquet")) if self._parts else [])
        frames = [_read_rows(p, columns, where) for p in files]
        if self._merged is None and self._blocks:
            df = self._concat(self._blocks)
            if where is not None:
                df = df[df[where[0]].isin(list(where[1]))]
            frames.append(df if columns is None else df[columns])
        return pd.concat(frames, ignore_index=True) if frames else none()

    def write(self, path: str | Path) -> Path:
        """Write the whole table to ``path`` (parquet), merging streamed parts one at a time."""
        path = Path(path)
        if self._parts == 0:
            io.write_parquet(path, self._concat(self._blocks))
            return path
        self.flush()
        import pyarrow.parquet as pq

        assert self.parts_dir is not None
        parts = sorted(self.parts_dir.glob("part-*.parquet"))
        with io.atomic_path(path, suffix=".parquet") as tmp:
            writer = None
            try:
                for p in parts:
                    t = pq.read_table(p)
                    if writer is None:
                        writer = pq.ParquetWriter(tmp, t.schema)
                    writer.write_table(t.cast(writer.schema) if t.schema != writer.schema else t)
            finally:
                if writer is not None:
                    writer.close()
        return path

    def finish(self) -> Path | None:
        """Streaming tables: merge the parts into ``<dir>/<name>.parquet`` and remove them."""
        if self.directory is None:
            return None
        if self._merged is not None:
            return self._merged
        out = self.write(self.directory / f"{self.name}.parquet")
        if self.parts_dir is not None and self.parts_dir.exists():
            shutil.rmtree(self.parts_dir, ignore_errors=True)
        self._merged = out
        self._blocks = []
        return out

    def stream_to(self, directory: str | Path, chunk_steps: int = CHUNK_STEPS) -> None:
        """Stream this (still empty) table into ``directory`` from now on."""
        if self.rows or self._parts:
            raise ValueError(f"table '{self.name}' already holds records")
        self.directory = Path(directory)
        self.chunk_steps = int(chunk_steps)

    def moved(self, directory: str | Path) -> None:
        """The finished table's directory was moved to ``directory``."""
        if self._merged is not None:
            self._merged = Path(directory) / self._merged.name
            self.directory = Path(directory)


def _read_rows(path: Path, columns: list[str] | None,
               where: tuple[str, list[Any]] | None) -> pd.DataFrame:
    """``columns`` of the rows of one parquet file whose ``where[0]`` is one of ``where[1]``,
    a batch at a time (a filter given to ``read_table`` reads whole columns first)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path)
    if where is None:
        return f.read(columns=columns).to_pandas()
    cols = None if columns is None else list(dict.fromkeys([*columns, where[0]]))
    keep = pa.array(list(where[1]))
    kept = [b.filter(pc.is_in(b.column(where[0]), value_set=keep))
            for b in f.iter_batches(batch_size=READ_BATCH, columns=cols)]
    if kept:
        table = pa.Table.from_batches(kept)
    else:  # a file without rows
        table = f.schema_arrow.empty_table()
        table = table if cols is None else table.select(cols)
    df = table.to_pandas()
    return df if columns is None else df[columns]

