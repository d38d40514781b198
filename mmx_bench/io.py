"""Small file helpers: atomic writes (temp file, then rename), digests, CSV text and Markdown tables."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import numbers
import os
import tempfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # once, at import: reading it means setting it, which is not thread-safe


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the new one, never half."""
    write_all({Path(path): data})


def atomic_write_text(path: Path, text: str) -> None:
    write_all({Path(path): text})


def atomic_torch_save(path: Path, obj: object) -> None:
    """``torch.save`` to ``path`` atomically (a checkpoint or a cache is whole or absent)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def fmt(x: float | None, spec: str = ".3f", missing: str = "-") -> str:
    """A number for a report's cell, ``missing`` where there is none (None or NaN); infinities as ``inf``."""
    return missing if x is None or (isinstance(x, numbers.Real) and math.isnan(x)) else f"{x:{spec}}"


def short_digest(obj: object) -> str:
    """16 hex characters of the sha256 of ``obj`` as sorted-key JSON: the identity of a setting (a tag value)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def write_all(files: dict[Path, str | bytes]) -> None:
    """Write several files (a table's .csv and .md, say) all or none, each atomically: every one goes to
    a temporary file first (fsynced, with the user's usual mode), and only when all are written are
    they renamed into place; a failure before that leaves every old file as it was and no temp file."""
    tmps: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            tmps.append((tmp, path))
            with os.fdopen(fd, "wb") as f:
                f.write(data.encode() if isinstance(data, str) else data)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600
    except BaseException:
        for tmp, _ in tmps:
            Path(tmp).unlink(missing_ok=True)
        raise
    for tmp, path in tmps:
        os.replace(tmp, path)


def csv_cell(x: object) -> str:
    """A value as the suite's CSV files hold it: floats (numpy's too) to 6 significant digits, NaN and
    None as an empty cell, anything else as ``str``."""
    if x is None:
        return ""
    if isinstance(x, numbers.Real) and not isinstance(x, numbers.Integral):
        return "" if math.isnan(x) else f"{x:.6g}"
    return str(x)


def as_is(x: object) -> str:
    """A value exactly as ``str`` writes it (results already rounded where they were measured); None empty."""
    return "" if x is None else str(x)


def csv_text(header: Sequence[str], rows: Iterable[Sequence[object]], cell: Callable[[object], str] = csv_cell) -> str:
    """The one CSV writer: a header, then the rows with each value through ``cell``; the csv module
    quotes a value that holds a comma, a quote or a line break."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows([cell(v) for v in r] for r in rows)
    return buf.getvalue()


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]], align: str | None = None) -> str:
    """A GitHub Markdown table; ``align`` is one of l/r/c per column (default: left)."""
    align = align or "l" * len(header)
    rule = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(rule[a] for a in align) + " |"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def fmt_s(s: float) -> str:
    """Seconds as ``1h05m`` or ``4m07s`` (progress lines and estimates)."""
    s = round(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
