"""The vectorized paths of relabel-join against plain references: batch text cleaning, duplicate
merging, the tables it writes, and the timeline files ingest writes for it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.config import LabelsConfig, Pipeline
from ltdata.labels.synthetic import write_labels
from ltdata.labels.text import _clean_bytes, clean_array, clean_text
from ltdata.labels.timeline import EPISODE_TIMELINE, INDEX_FILE, load_index, timeline_table
from ltdata.stages.relabel_join import LABEL_SCHEMA, LABELS_FILE, merge_encoded, merge_segments, relabel_join
from ltdata.store import SEGMENT_SCHEMA, SEGMENTS_FILE, Store

_ALPHABET = [chr(c) for c in range(128)] + ["a"] * 40 + [" "] * 30 + list("’‘“”é\u3000\u00a0\u2028\x85ﬁＰİ👉…—")


def _random_texts(rng: np.random.Generator, n: int, ascii_only: bool = False) -> list[str]:
    alphabet = _ALPHABET[:198] if ascii_only else _ALPHABET
    return ["".join(rng.choice(alphabet, int(rng.integers(0, 25)))) for _ in range(n)]


@pytest.mark.parametrize("nfkc", [False, True])
@pytest.mark.parametrize("lowercase", [False, True])
def test_batch_cleaning_is_the_rule(nfkc, lowercase):
    rng = np.random.default_rng(int(nfkc) * 2 + int(lowercase))
    texts = _random_texts(rng, 4000) + ["", " ", "'", "a'b", "  a  ", "\x00", "\x00a\x00", "a ' b", None]
    expected = [None if t is None else clean_text(t, nfkc=nfkc, lowercase=lowercase) for t in texts]
    chunked = pa.chunked_array([texts[:100], texts[100:]])
    for arr, start in ((pa.array(texts), 0), (pa.array(texts).slice(7), 7), (chunked, 0)):
        assert clean_array(arr, nfkc=nfkc, lowercase=lowercase).to_pylist() == expected[start:]
    ascii_texts = _random_texts(rng, 4000, ascii_only=True)  # the byte-table path alone, no per-string fallback
    want = [clean_text(t, nfkc=nfkc, lowercase=lowercase) for t in ascii_texts]
    assert _clean_bytes(pa.array(ascii_texts), nfkc, lowercase).to_pylist() == want


def _pieces(rng: np.random.Generator, n: int) -> pa.Table:
    """Label pieces with many exact duplicates spread over files and rows."""
    return pa.table({
        "episode_id": [f"ep{int(i)}" for i in rng.integers(0, 4, n)],
        "run": rng.integers(0, 2, n), "first_step": (fs := rng.integers(0, 3, n)),
        "last_step": fs + rng.integers(0, 2, n),
        "n_steps": np.ones(n, np.int64), "start_ns": np.zeros(n, np.int64), "end_ns": np.zeros(n, np.int64),
        "instruction_raw": [f"raw {i}" for i in range(n)], "instruction": [f"t{int(i)}" for i in rng.integers(0, 3, n)],
        "annotator": [f"a{int(i)}" for i in rng.integers(0, 3, n)], "label_id": [None] * n,
        "source_file": [f"/f{int(i)}.csv" for i in rng.integers(0, 3, n)], "source_row": rng.permutation(n),
    }, schema=LABEL_SCHEMA)


def test_merge_matches_reference_and_ignores_input_order():
    rng = np.random.default_rng(0)
    pieces = _pieces(rng, 3000)
    groups: dict[tuple, list[dict]] = {}
    for r in pieces.to_pylist():
        groups.setdefault((r["episode_id"], r["run"], r["first_step"], r["last_step"], r["instruction"]), []).append(r)
    want = [(k, min(rs, key=lambda r: (r["source_file"], r["source_row"]))["instruction_raw"], len(rs))
            for k, rs in sorted(groups.items())]
    merged = merge_segments(pieces)
    assert merged.schema.equals(SEGMENT_SCHEMA)
    got = [((r["episode_id"], r["run"], r["first_step"], r["last_step"], r["instruction"]), r["instruction_raw"],
            r["count"]) for r in merged.to_pylist()]
    assert got == want
    shuffled = pieces.take(pa.array(rng.permutation(pieces.num_rows)))
    assert merge_segments(shuffled).equals(merged)
    halves = pa.concat_tables([shuffled.slice(0, 1000), shuffled.slice(1000)])
    assert merge_encoded(halves).cast(SEGMENT_SCHEMA).equals(merged)
    assert len(set(merged.column("segment_id").to_pylist())) == merged.num_rows
    assert merge_segments(LABEL_SCHEMA.empty_table()).num_rows == 0


def _labels(path: Path, eid: str, text: str) -> Path:
    return write_labels(path, pa.table({"episode_id": [eid, eid], "start_s": [1.0, 2.0], "end_s": [4.0, 4.5],
                                        "instruction": [text, text + "!"]}))


def test_written_tables_read_back_with_the_store_schemas(store_dir, tmp_path):
    relabel_join(store_dir, [_labels(tmp_path / "a.csv", "ep0000", "push it")], Pipeline(labels=LabelsConfig()))
    assert pq.read_schema(store_dir / SEGMENTS_FILE).equals(SEGMENT_SCHEMA)
    assert pq.read_schema(store_dir / LABELS_FILE).equals(LABEL_SCHEMA)
    seg = Store.open(store_dir).segments()
    assert seg.column("count").to_pylist() == [1, 1] and set(seg.column("instruction").to_pylist()) == {"push it"}


def test_lost_pieces_file_joins_the_kept_files_again(store_dir, tmp_path):
    a, b = _labels(tmp_path / "a.csv", "ep0000", "a"), _labels(tmp_path / "b.csv", "ep0001", "b")
    relabel_join(store_dir, [a], Pipeline(labels=LabelsConfig()))
    (store_dir / LABELS_FILE).unlink()
    report = relabel_join(store_dir, [b], Pipeline(labels=LabelsConfig()))
    assert report.labels_read == 4 and report.files == 2
    seg = Store.open(store_dir).segments()
    assert set(seg.column("instruction").to_pylist()) == {"a", "b"}
    relabel_join(store_dir, [a, b], Pipeline(labels=LabelsConfig()), replace=True)
    assert Store.open(store_dir).segments().equals(seg)


def test_index_is_built_from_the_timelines_ingest_wrote(store_dir, monkeypatch):
    store = Store.open(store_dir)
    eps = store.episodes()
    for e in eps.to_pylist():
        written = pq.read_table(store.episode_dir(e["episode_id"]) / EPISODE_TIMELINE)
        frames = store.frames(e["episode_id"], e["primary_camera"])
        assert written.equals(timeline_table(e["episode_id"], frames, e["fingerprint"]))
    shutil.rmtree(store_dir / Path(INDEX_FILE).parent, ignore_errors=True)
    reference, counts, built = load_index(store, eps)
    assert built == eps.num_rows and counts.sum() == reference.num_rows

    def no_frames(*_args, **_kwargs):
        raise AssertionError("the frame table was read although ingest wrote the timeline")

    shutil.rmtree(store_dir / Path(INDEX_FILE).parent)
    monkeypatch.setattr(Store, "frames", no_frames)
    index, _, _ = load_index(store, eps)
    assert index.equals(reference)
    monkeypatch.undo()
    stale = store.episode_dir(eps.column("episode_id")[0].as_py()) / EPISODE_TIMELINE  # a file from another fingerprint
    table = pq.read_table(stale)
    pq.write_table(table.set_column(1, "fingerprint", pa.array(["old"] * table.num_rows)), stale)
    shutil.rmtree(store_dir / Path(INDEX_FILE).parent)
    assert load_index(store, eps)[0].equals(reference)  # rebuilt from that episode's frames, same pieces
    assert load_index(store, eps)[2] == 0  # and cached
