"""relabel-join's tables: label pieces and segments, kept dictionary-encoded in memory, and the
merge of exact duplicates into segments (integer keys sorted by numpy, no string copied).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..store import SEGMENT_SCHEMA, atomic_write_parquet

__all__ = ["LABEL_ENCODED", "LABEL_SCHEMA", "SEGMENT_ENCODED", "merge_encoded", "merge_segments", "sort_pieces",
           "write_table"]

# One row per accepted label piece (a label split at a gap gives one piece per run).
LABEL_SCHEMA = pa.schema([f for f in SEGMENT_SCHEMA if f.name not in ("segment_id", "count")])


def _encoded(schema: pa.Schema, plain: tuple[str, ...] = ()) -> pa.Schema:
    """The schema with its string columns dictionary-encoded (cheap to take, sort and write)."""
    return pa.schema([pa.field(f.name, pa.dictionary(pa.int32(), f.type))
                      if f.type == pa.string() and f.name not in plain else f for f in schema])


# In memory, label pieces and segments keep their strings dictionary-encoded; the files are written
# without the Arrow schema so they read back as SEGMENT_SCHEMA / LABEL_SCHEMA (plain strings).
LABEL_ENCODED = _encoded(LABEL_SCHEMA)
SEGMENT_ENCODED = _encoded(SEGMENT_SCHEMA, plain=("segment_id",))


def _text_hashes(instructions: pa.Array) -> pa.Array:
    """Stable 40-bit hash per string (13 decimal digits), vectorized over the UTF-8 bytes (polynomial
    mod 2^64)."""
    instructions = instructions.cast(pa.large_string()) if instructions.type == pa.string() else instructions
    first = instructions.offset
    offsets = np.frombuffer(instructions.buffers()[1], np.int64)[first: first + len(instructions) + 1]
    values = instructions.buffers()[2]
    data = np.frombuffer(values, np.uint8) if values is not None else np.zeros(0, np.uint8)
    lengths = np.diff(offsets)
    sel = data[offsets[0]:offsets[-1]].astype(np.uint64)
    pos = np.arange(sel.size) - np.repeat(offsets[:-1] - offsets[0], lengths)
    with np.errstate(over="ignore"):
        powers = np.cumprod(np.full(int(lengths.max(initial=0)) + 1, 1099511628211, np.uint64))
        terms = (sel + np.uint64(1)) * powers[pos]
        h = np.zeros(lengths.size, np.uint64)
        nonempty = lengths > 0
        h[nonempty] = np.add.reduceat(terms, (offsets[:-1] - offsets[0])[nonempty]) if sel.size else 0
        h = (h ^ (h >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
        h ^= lengths.astype(np.uint64)
    short = (h >> np.uint64(24)).astype(np.int64)
    return pc.utf8_lpad(pc.cast(pa.array(short), pa.string()), 13, "0")


def _codes(values: pa.Array | pa.ChunkedArray) -> tuple[np.ndarray, pa.DictionaryArray]:
    """Each value's rank among the distinct values in Arrow's (byte) sort order, and the values as
    one dictionary array (a dictionary that repeats a value still gives both rows one rank)."""
    arr = values.combine_chunks() if isinstance(values, pa.ChunkedArray) else values
    enc = arr if pa.types.is_dictionary(arr.type) else arr.dictionary_encode()
    distinct = enc.dictionary.dictionary_encode()
    rank = np.empty(len(distinct.dictionary), np.int64)
    rank[pc.sort_indices(distinct.dictionary).to_numpy()] = np.arange(len(distinct.dictionary))
    return rank[distinct.indices.to_numpy()][enc.indices.to_numpy()], enc


def _packed(keys: list[np.ndarray]) -> list[np.ndarray]:
    """Non-negative integer keys packed into as few int64 keys as fit, same lexicographic order."""
    out: list[np.ndarray] = []
    used = 63
    for k in keys:
        bits = max(int(k.max(initial=0)).bit_length(), 1)
        if used + bits > 63:
            out.append(k.astype(np.int64))
            used = bits
        else:
            out[-1] = (out[-1] << bits) | k
            used += bits
    return out


def _lexsort(keys: list[np.ndarray]) -> np.ndarray:
    """Stable order by keys, the first most significant (np.lexsort wants them the other way)."""
    return np.lexsort(tuple(reversed(keys))) if len(keys) > 1 else np.argsort(keys[0], kind="stable")


def _piece_order(pieces: pa.Table) -> list[np.ndarray]:
    """The (source file, source row, run) order key of label pieces, packed."""
    src, _ = _codes(pieces.column("source_file"))
    return _packed([src, pieces.column("source_row").to_numpy(), pieces.column("run").to_numpy()])


def sort_pieces(pieces: pa.Table) -> pa.Table:
    """Pieces in (source file, source row, run) order (a no-op when they already are)."""
    keys = _piece_order(pieces)
    if len(keys) == 1 and np.all(keys[0][1:] >= keys[0][:-1]):
        return pieces
    return pieces.take(pa.array(_lexsort(keys)))


def merge_encoded(pieces: pa.Table) -> pa.Table:
    """Exact duplicates (episode, run, step range, cleaned text) -> one row with their count.

    The kept row is the first in (source file, source row) order, so the result does not depend
    on the order files were joined in. Rows come out sorted by episode, run, steps and text. All
    keys are integer codes (string columns ranked once per distinct value), sorted by numpy; the
    result (SEGMENT_ENCODED) keeps the strings dictionary-encoded, so no string is copied.
    """
    if pieces.num_rows == 0:
        return SEGMENT_ENCODED.empty_table()
    pieces = pieces.combine_chunks()  # one chunk per column, dictionaries unified
    episode, episode_enc = _codes(pieces.column("episode_id"))
    text, text_enc = _codes(pieces.column("instruction"))
    group = _packed([episode, *(pieces.column(c).to_numpy() for c in ("run", "first_step", "last_step")), text])
    order = _lexsort(group + _piece_order(pieces))
    change = np.zeros(order.size, bool)
    change[0] = True
    for k in group:
        sk = k[order]
        change[1:] |= sk[1:] != sk[:-1]
    starts = np.flatnonzero(change)
    kept = pa.array(order[starts])
    out = pieces.take(kept)
    hashes = pc.take(_text_hashes(text_enc.dictionary), text_enc.indices.take(kept))
    episode_ids = pc.take(episode_enc.dictionary, episode_enc.indices.take(kept))
    seg_id = pc.binary_join_element_wise(
        episode_ids, pc.cast(out.column("run"), pa.string()),
        pc.binary_join_element_wise(pc.cast(out.column("first_step"), pa.string()),
                                    pc.cast(out.column("last_step"), pa.string()), "-"),
        hashes, "/")
    counts = pa.array(np.diff(np.append(starts, order.size)))
    out = out.append_column("segment_id", seg_id).append_column("count", counts)
    return out.select(SEGMENT_ENCODED.names).cast(SEGMENT_ENCODED)


def merge_segments(pieces: pa.Table) -> pa.Table:
    """``merge_encoded`` as a plain SEGMENT_SCHEMA table (strings materialized)."""
    return merge_encoded(pieces).cast(SEGMENT_SCHEMA)


def write_table(path: Path, table: pa.Table) -> None:
    """Atomic Parquet write, cheap for these tables: dictionary pages straight from the encoded
    columns, no compression, statistics only on the integer columns, no Arrow schema (so the
    file reads back with plain string columns)."""
    encoded = [f.name for f in table.schema if pa.types.is_dictionary(f.type)]
    numeric = [f.name for f in table.schema if pa.types.is_integer(f.type)]
    atomic_write_parquet(path, table, compression="none", use_dictionary=encoded, write_statistics=numeric,
                         store_schema=False)
