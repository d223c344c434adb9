"""Numeric text tables (COLMAP text models, NVM files) parsed and written as flat arrays.

Benchmark models hold millions of 2D points, so the only per-line Python work is splitting
the text: numbers are converted and formatted by whole-array numpy calls, and rows of varying
length (an image's 2D points, a point's track) stay flat, delimited by CSR offsets. A parse
error names the first bad line, found only once the fast path has failed.
"""

from __future__ import annotations

from itertools import chain
from pathlib import Path

import numpy as np

from ..errors import DgclocError


def csr_offsets(lengths: np.ndarray) -> np.ndarray:
    """(N+1,) int64 start of each of N consecutive runs of ``lengths``, then the total."""
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def data_lines(path: Path, keep_empty: bool = False) -> list[tuple[int, str]]:
    """(1-based line number, stripped line) of every non-comment line of ``path``."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DgclocError(f"cannot read: {err}", path) from None
    return [(n, s.strip()) for n, s in enumerate(text.splitlines(), start=1)
            if not s.lstrip().startswith("#") and (keep_empty or s.strip())]


def parse_floats(tokens: list[str], path: Path, line: int) -> np.ndarray:
    """The tokens of one line as float64; an error names ``line`` of ``path``."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        raise DgclocError(f"line {line}: expected numbers, got {' '.join(tokens)[:80]!r}",
                          path) from None


def parse_flat_floats(rows: list[tuple[int, list[str]]], path: Path) -> np.ndarray:
    """All tokens of many (line number, tokens) rows as one float64 array."""
    try:
        return np.array(list(chain.from_iterable(t for _, t in rows)), dtype=np.float64)
    except ValueError:
        for number, tokens in rows:
            parse_floats(tokens, path, number)
        raise


def format_numbers(values: np.ndarray) -> np.ndarray:
    """Shortest round-trip text of each number (integers print without a decimal point)."""
    return np.char.mod("%.17g", np.asarray(values, dtype=np.float64))


def join_rows(table: np.ndarray) -> np.ndarray:
    """One space-joined string per row of a 2D string array."""
    out = table[:, 0]
    for col in range(1, table.shape[1]):
        out = np.char.add(np.char.add(out, " "), table[:, col])
    return out


def join_records(heads: np.ndarray, items: np.ndarray, counts: np.ndarray) -> str:
    """Each head on a new line, followed by its ``counts[i]`` items (consecutive in
    ``items``, each carrying its own leading separator): a point line and its track,
    interleaved without a per-record loop."""
    head_pos = csr_offsets(counts)[:-1] + np.arange(len(heads))
    tokens = np.empty(len(heads) + len(items), dtype=object)
    is_head = np.zeros(len(tokens), bool)
    is_head[head_pos] = True
    tokens[head_pos] = np.char.add("\n", heads)
    tokens[~is_head] = items
    return "".join(tokens.tolist())
