"""Frame PTS of an MP4/MOV video track from its sample tables, without reading the media data.

Plain ingest needs each frame's presentation time, not its pixels. In an ISO-BMFF file those are
in `moov` (stts, ctts), a few kB; demuxing reads every packet of `mdat` to learn the same. The
tables give what FFmpeg's mov demuxer reports (pts = dts + composition offset - the edit's media
time, time base = 1 / mdhd timescale) when at most one edit shifts the track and covers every
sample, as libx264 with B-frames writes it (the edit starts at the first frame's composition
offset). Other edit lists leave `pts` None (the caller demuxes); fragmented files, several video
tracks and stz2 sizes give no track at all. The sample count and every sample's data extent are
known either way: data past the end of the file means the container is truncated.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MP4_SUFFIXES = (".mp4", ".mov", ".m4v")
_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts"}


# sample-entry types of the codecs FFmpeg names (others: the caller asks FFmpeg)
CODECS = {b"avc1": "h264", b"avc3": "h264", b"hvc1": "hevc", b"hev1": "hevc", b"av01": "av1", b"vp09": "vp9",
          b"mp4v": "mpeg4"}


@dataclass(frozen=True)
class Mp4Track:
    pts: np.ndarray | None  # int64, in sample order (decode order); None when an edit list needs FFmpeg's rules
    timescale: int
    data_end: np.ndarray  # int64 end offset of each sample's data in the file
    file_size: int
    codec: str | None = None  # FFmpeg's codec name, when the file holds this one track only and its type is known
    width: int = 0
    height: int = 0

    @property
    def n_samples(self) -> int:
        return int(self.data_end.size)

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


def cut_box(path: Path) -> tuple[str, int, int, int] | None:
    """(type, offset, declared end, file size) of a top-level box that runs past the end of the file
    (a cut or unfinished file: the moov-first mdat or the last fragment of a fragmented file), else None."""
    with path.open("rb") as f:
        f.seek(0, 2)
        size = f.tell()
        pos = 0
        while pos < size:
            f.seek(pos)
            head = f.read(16)
            box = _header(head, 0, size - pos) if len(head) >= 8 else None
            if box is None:
                return (head[4:8].decode("latin-1") if len(head) >= 8 else "?", pos, pos + 8, size)
            kind, _, length = box
            if pos + length > size:
                return kind.decode("latin-1"), pos, pos + length, size
            pos += length
    return None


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
    """The video track's sample PTS and data extents, or None when the tables cannot describe it."""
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
    stts, ctts, stsz, stsc, offsets, timescale, edit, entry = videos[0]
    n = int(stsz.size)
    if n == 0 or offsets.size == 0:
        return None
    data_end = _data_end(stsz, stsc, offsets)
    if data_end is None:
        return None
    kind, width, height = entry
    codec = CODECS.get(kind) if len(found) == 1 else None
    return Mp4Track(_pts(stts, ctts, n, timescale, movie_timescale, edit), timescale, data_end, path.stat().st_size,
                    codec, width, height)


def _data_end(stsz: np.ndarray, stsc: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """Where each sample's data ends: samples per chunk (stsc gives runs of chunks) from the chunk offsets."""
    n = int(stsz.size)
    firsts = stsc[:, 0].astype(np.int64) - 1
    runs = np.diff(np.append(firsts, offsets.size))
    if firsts.size == 0 or firsts[0] != 0 or np.any(runs <= 0):
        return None
    per_chunk = np.repeat(stsc[:, 1].astype(np.int64), runs)
    if per_chunk.sum() != n:
        return None
    csum = np.cumsum(stsz.astype(np.int64))
    before = np.repeat(np.concatenate([[0], csum])[np.cumsum(per_chunk) - per_chunk], per_chunk)
    return offsets.astype(np.int64)[np.repeat(np.arange(offsets.size), per_chunk)] + csum - before


def _pts(stts: np.ndarray, ctts: np.ndarray | None, n: int, timescale: int, movie_timescale: int,
         edit: tuple[int, int] | None) -> np.ndarray | None:
    """PTS as FFmpeg reports them, or None when its edit-list rules would drop or move samples."""
    deltas = np.repeat(stts[:, 1].astype(np.int64), stts[:, 0].astype(np.int64))
    if deltas.size != n:
        return None
    pts = np.concatenate([[0], np.cumsum(deltas[:-1])])
    if ctts is not None:
        comp = np.repeat(ctts[:, 1].astype(np.int64), ctts[:, 0].astype(np.int64))
        if comp.size != n:
            return None
        pts = pts + comp
    if edit is not None:  # one edit from media time M: FFmpeg shifts by M and cuts what lies outside it
        duration, media_time = edit
        if media_time < 0:
            return None
        pts = pts - media_time
        if not movie_timescale or pts.min() < 0 or duration * timescale <= pts.max() * movie_timescale:
            return None
    return pts if pts.min() >= 0 else None


def _track(buf: bytes, start: int, end: int):
    """A video trak's (stts, ctts, stsz, stsc, chunk offsets, timescale, edit (duration, media time) or
    None, first sample entry (type, width, height)); "other" for a trak of another kind; None when it
    needs a demux."""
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
        duration, media_time, rate = struct.unpack_from(">Qqi" if wide else ">Iii", buf, a + 8)
        if count != 1 or rate != 1 << 16:
            media_time = -1  # several edits or another rate: FFmpeg's rules, not ours (-1: an empty edit)
        edit = (duration, media_time)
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
    if timescale <= 0 or b"stsd" not in tables:
        return None
    a = tables[b"stsd"] + 8  # first sample entry: size, type, then a visual entry's fields
    kind = bytes(buf[a + 4:a + 8])
    width, height = struct.unpack_from(">HH", buf, a + 32) if a + 36 <= end else (0, 0)
    return stts, ctts, stsz, stsc, offsets, timescale, edit, (kind, width, height)
