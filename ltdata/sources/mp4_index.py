"""Frame PTS of an MP4/MOV video track from its sample tables, without reading the media data.

Plain ingest needs each frame's presentation time, not its pixels. In an ISO-BMFF file those are
in `moov` (stts, ctts), a few kB; demuxing reads every packet of `mdat` to learn the same. The
tables give what FFmpeg's mov demuxer reports (pts = dts + composition offset, time base =
1 / mdhd timescale) when no edit list shifts or cuts the track, so anything else (edit lists other
than one plain edit, fragmented files, several video tracks, stz2 sizes) returns None and the
caller demuxes. Every sample's data must lie inside the file, or the container is truncated.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MP4_SUFFIXES = (".mp4", ".mov", ".m4v")
_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts"}


@dataclass(frozen=True)
class Mp4Track:
    pts: np.ndarray  # int64, in sample order (decode order)
    timescale: int
    data_end: np.ndarray  # int64 end offset of each sample's data in the file
    file_size: int

    def first_sample_past_eof(self) -> int | None:
        past = np.flatnonzero(self.data_end > self.file_size)
        return int(past[0]) if past.size else None


def _header(buf: bytes, pos: int, end: int) -> tuple[bytes, int, int] | None:
    """(type, header length, box size) of the box at buf[pos:] whose container ends at `end`;
    None when the header is cut off or its size is impossible."""
    if pos + 8 > len(buf):
        return None
    size, kind = struct.unpack_from(">I4s", buf, pos)
    head = 8
    if size == 1:
        if pos + 16 > len(buf):
            return None
        size, head = struct.unpack_from(">Q", buf, pos + 8)[0], 16
    elif size == 0:
        size = end - pos  # extends to the end of its container
    return (kind, head, size) if size >= head else None


def _boxes(buf: bytes, start: int, end: int):
    """(type, payload start, payload end) of the boxes in buf[start:end]."""
    pos = start
    while pos + 8 <= end:
        box = _header(buf, pos, end)
        if box is None or pos + box[2] > end:
            return
        kind, head, size = box
        yield kind, pos + head, pos + size
        pos += size


def _moov(path: Path) -> bytes | None:
    """The moov box's bytes, found by walking the top-level boxes (mdat is skipped, not read)."""
    with path.open("rb") as f:
        f.seek(0, 2)
        size = f.tell()
        pos = 0
        while pos + 8 <= size:
            f.seek(pos)
            box = _header(f.read(16), 0, size - pos)
            if box is None:
                return None
            kind, _, length = box
            if kind == b"moov":
                f.seek(pos)
                data = f.read(length)
                return data if len(data) == length else None
            pos += length
    return None


def _table(buf: bytes, start: int, fmt: str, fields: int) -> np.ndarray:
    """A full box's entry table: version/flags, entry count, then `fields` big-endian values each."""
    (count,) = struct.unpack_from(">I", buf, start + 4)
    return np.frombuffer(buf, dtype=np.dtype(fmt), count=count * fields, offset=start + 8).reshape(count, fields)


def read_mp4_track(path: Path) -> Mp4Track | None:
    """The video track's sample PTS and data extents, or None when a demux is needed."""
    moov = _moov(path)
    if moov is None:
        return None
    movie_timescale = 0
    found = []
    for kind, a, b in _boxes(moov, 8, len(moov)):
        if kind == b"mvex":
            return None  # fragmented: the samples live in moof boxes
        if kind == b"mvhd":
            movie_timescale = struct.unpack_from(">I", moov, a + (20 if moov[a] == 1 else 12))[0]
        if kind == b"trak":
            found.append(_track(moov, a, b))
    videos = [t for t in found if isinstance(t, tuple)]
    if len(videos) != 1 or None in found:
        return None
    stts, ctts, stsz, stsc, offsets, timescale, edit = videos[0]
    deltas = np.repeat(stts[:, 1].astype(np.int64), stts[:, 0].astype(np.int64))
    n = int(stsz.size)
    if deltas.size != n or n == 0 or offsets.size == 0:
        return None
    starts = np.concatenate([[0], np.cumsum(deltas[:-1])])
    if edit is not None:  # one plain edit (media time 0) must cover every sample, or FFmpeg cuts the track
        if not movie_timescale or edit * timescale < starts[-1] * movie_timescale:
            return None
    pts = starts
    if ctts is not None:
        comp = np.repeat(ctts[:, 1].astype(np.int64), ctts[:, 0].astype(np.int64))
        if comp.size != n or comp.min() < 0:
            return None
        pts = starts + comp
    # samples per chunk (stsc gives runs of chunks), then where each sample's data ends
    firsts = stsc[:, 0].astype(np.int64) - 1
    runs = np.diff(np.append(firsts, offsets.size))
    if firsts.size == 0 or firsts[0] != 0 or np.any(runs <= 0):
        return None
    per_chunk = np.repeat(stsc[:, 1].astype(np.int64), runs)
    if per_chunk.sum() != n:
        return None
    csum = np.cumsum(stsz.astype(np.int64))
    before = np.repeat(np.concatenate([[0], csum])[np.cumsum(per_chunk) - per_chunk], per_chunk)
    data_end = offsets.astype(np.int64)[np.repeat(np.arange(offsets.size), per_chunk)] + csum - before
    return Mp4Track(pts, timescale, data_end, path.stat().st_size)


def _track(buf: bytes, start: int, end: int):
    """A video trak's (stts, ctts, stsz, stsc, chunk offsets, timescale, edit duration or None);
    "other" for a trak of another kind; None when it needs a demux."""
    tables: dict[bytes, int] = {}

    def walk(a: int, b: int) -> None:
        for kind, x, y in _boxes(buf, a, b):
            tables.setdefault(kind, x)
            if kind in _CONTAINERS:
                walk(x, y)

    walk(start, end)
    if b"hdlr" not in tables or b"mdhd" not in tables:
        return None
    if buf[tables[b"hdlr"] + 8:tables[b"hdlr"] + 12] != b"vide":
        return "other"
    edit = None
    if b"elst" in tables:
        a = tables[b"elst"]
        wide = buf[a] == 1
        count = struct.unpack_from(">I", buf, a + 4)[0]
        edit, media_time = struct.unpack_from(">Qq" if wide else ">Ii", buf, a + 8)
        if count != 1 or media_time != 0:
            return None  # a shifted or cut track: FFmpeg rewrites its timestamps
    if b"stz2" in tables or not all(k in tables for k in (b"stts", b"stsz", b"stsc")):
        return None
    a = tables[b"mdhd"]
    timescale = struct.unpack_from(">I", buf, a + (20 if buf[a] == 1 else 12))[0]
    stts = _table(buf, tables[b"stts"], ">u4", 2)
    ctts = None
    if b"ctts" in tables:
        a = tables[b"ctts"]
        ctts = _table(buf, a, ">i4" if buf[a] == 1 else ">u4", 2)
        if buf[a] == 0 and np.any(ctts[:, 1] >= 2**31):
            return None
    a = tables[b"stsz"]
    size, count = struct.unpack_from(">II", buf, a + 4)
    stsz = np.full(count, size, np.uint32) if size else np.frombuffer(buf, ">u4", count=count, offset=a + 12)
    stsc = _table(buf, tables[b"stsc"], ">u4", 3)
    if b"co64" in tables:
        offsets = _table(buf, tables[b"co64"], ">u8", 1)[:, 0]
    elif b"stco" in tables:
        offsets = _table(buf, tables[b"stco"], ">u4", 1)[:, 0]
    else:
        return None
    if timescale <= 0:
        return None
    return stts, ctts, stsz, stsc, offsets, timescale, edit
