"""Where the data of a mesh file ends, found in bounded memory, and the rule for what follows it.

A reader hands its parser only the bytes of the elements its header declares. Text files are
streamed in blocks of whole lines (:func:`line_blocks`), which numpy classifies without decoding
them, so neither padding nor a lying header makes memory follow the file size: the most held at
once is ``CHUNK_BYTES + MAX_LINE_BYTES`` of the file. After the declared elements at most
:data:`MAX_TRAILING_BYTES` of blank bytes may follow (:func:`check_trailing`); more is refused
unread. Formats without header counts must not end with more blank bytes than that
(:func:`check_blank_tail`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import IO, Iterator

import numpy as np

from ..errors import MeshError

#: Bytes read from a text file at a time.
CHUNK_BYTES = 1 << 18
#: Longest line of a text mesh file; a longer one is refused as corrupt or padded.
MAX_LINE_BYTES = 1 << 20
#: Most bytes allowed after the declared elements (a final newline, an editor's padding); they
#: must be blank. More is refused without being read.
MAX_TRAILING_BYTES = 4096
#: What may fill the end of a file without header counts.
_BLANK_BYTES = b" \t\r\n\v\f\0"


@dataclass(frozen=True)
class Lines:
    """The whole lines of one block of a file.

    Attributes
    ----------
    offset : int
        File offset of the block's first byte.
    block : (b,) uint8 array
    ends : (n,) int64 array
        Index of each line's break (``b`` for a last line without one).
    first : (n,) int64 array
        Index of each line's first non-blank byte; its end when the line is blank.
    """

    offset: int
    block: np.ndarray
    ends: np.ndarray
    first: np.ndarray

    def data_lines(self, comment: bytes | None = None) -> np.ndarray:
        """(n,) bool: the lines that are neither blank nor, with ``comment``, a comment."""
        data = self.first < self.ends
        if comment is not None:
            data &= self._first_bytes() != ord(comment)
        return data

    def starting_with(self, characters: bytes) -> np.ndarray:
        """(n,) bool: the lines whose first non-blank byte is one of ``characters``."""
        return self.data_lines() & np.isin(self._first_bytes(), np.frombuffer(characters, dtype=np.uint8))

    def keyword_lines(self, keyword: bytes) -> np.ndarray:
        """(n,) bool: the lines whose first token is the one-byte ``keyword``."""
        after = self.first + 1
        token_ends = (after >= self.ends) | _is_blank(self.block[np.minimum(after, len(self.block) - 1)])
        return self.starting_with(keyword) & token_ends

    def select(self, lines: np.ndarray) -> bytes:
        """The bytes of the lines where the (n,) bool ``lines`` is true, each with its break."""
        starts = np.concatenate([[0], self.ends[:-1] + 1])
        stops = np.minimum(self.ends + 1, len(self.block))
        return self.block[np.repeat(lines, stops - starts)].tobytes()

    def content_end(self, line: int) -> int:
        """File offset just after the last non-blank byte of ``line`` (a data line)."""
        start = self.first[line]
        content = np.flatnonzero(~_is_blank(self.block[start:self.ends[line]]))
        return self.offset + int(start + content[-1] + 1)

    def _first_bytes(self) -> np.ndarray:
        return self.block[np.minimum(self.first, len(self.block) - 1)]


def _is_break(data: np.ndarray) -> np.ndarray:
    """Python's ASCII line breaks (``str.splitlines``): \\n \\v \\f \\r and 28-30, so that lines here are
    the readers' lines."""
    return ((data >= 10) & (data <= 13)) | ((data >= 28) & (data <= 30))


def _is_blank(data: np.ndarray) -> np.ndarray:
    """Line breaks and Python's other ASCII whitespace (``str.split``): tab, 31 and space."""
    return ((data >= 9) & (data <= 13)) | ((data >= 28) & (data <= 32))


def line_blocks(handle: IO[bytes], start: int, name: str) -> Iterator[Lines]:
    """The lines of ``handle`` from byte ``start`` on, in blocks of about ``CHUNK_BYTES``.

    Raises
    ------
    MeshError
        A line longer than ``MAX_LINE_BYTES``.
    """
    handle.seek(start)
    carry, offset = b"", start
    while chunk := handle.read(CHUNK_BYTES):
        data = np.frombuffer(carry + chunk, dtype=np.uint8)
        breaks = np.flatnonzero(_is_break(data))
        cut = int(breaks[-1]) + 1 if len(breaks) else 0
        if cut:
            yield _lines(offset, data[:cut], breaks, name)
        carry, offset = data[cut:].tobytes(), offset + cut
        _check_line_length(len(carry), offset, name)
    if carry:
        block = np.frombuffer(carry, dtype=np.uint8)
        yield _lines(offset, block, np.array([len(block)]), name)


def _lines(offset: int, block: np.ndarray, ends: np.ndarray, name: str) -> Lines:
    starts = np.concatenate([[0], ends[:-1] + 1])
    longest = int(np.argmax(ends - starts))
    _check_line_length(int(ends[longest] - starts[longest]), offset + int(starts[longest]), name)
    first = starts.copy()  # right for empty lines and for lines that start with their content
    indented = (starts < ends) & _is_blank(block[np.minimum(starts, len(block) - 1)])
    if indented.any():
        content = np.flatnonzero(~_is_blank(block))
        found = np.append(content, len(block))[np.searchsorted(content, starts[indented])]
        first[indented] = np.minimum(found, ends[indented])
    return Lines(offset, block, ends, first)


def _check_line_length(length: int, offset: int, name: str) -> None:
    if length > MAX_LINE_BYTES:
        raise MeshError(f"{name}: the line at byte {offset} is longer than {MAX_LINE_BYTES} bytes "
                        f"(a corrupt or padded file)")


def data_end(handle: IO[bytes], start: int, n_lines: int, name: str, comment: bytes | None = None) -> int:
    """File offset just after the ``n_lines``-th data line from byte ``start`` on.

    Data lines are those that are not blank (nor, with ``comment``, comments); the offset is that
    of the line's last non-blank byte plus one, the end of the file when fewer lines follow, and
    ``start`` for no lines.
    """
    if n_lines == 0:
        return start
    seen, end = 0, start
    for lines in line_blocks(handle, start, name):
        count = np.cumsum(lines.data_lines(comment))
        if seen + count[-1] >= n_lines:
            return lines.content_end(int(np.searchsorted(count, n_lines - seen)))
        seen += int(count[-1])
        end = lines.offset + len(lines.block)
    return end


def count_keyword_lines(handle: IO[bytes], keywords: tuple[bytes, ...], name: str) -> tuple[int, ...]:
    """How many lines start with each one-byte keyword token (OBJ's ``v``, ``f``), streaming."""
    counts = [0] * len(keywords)
    for lines in line_blocks(handle, 0, name):
        for i, keyword in enumerate(keywords):
            counts[i] += int(np.count_nonzero(lines.keyword_lines(keyword)))
    return tuple(counts)


def check_trailing(handle: IO[bytes], end: int, size: int, name: str, declared: str,
                   comment: bytes | None = None) -> None:
    """Refuse data after byte ``end``, where the elements the header declares end.

    More than ``MAX_TRAILING_BYTES`` is refused without being read; fewer must be blank (or, with
    ``comment``, comment lines).

    Parameters
    ----------
    declared : str
        What the header declares, for the message (e.g. ``"3 vertices and 1 faces"``).
    """
    trailing = size - end
    if trailing > MAX_TRAILING_BYTES:
        raise MeshError(f"{name}: wrong element count or a padded file: {trailing} bytes follow the "
                        f"{declared} the header declares (at most {MAX_TRAILING_BYTES} blank bytes may)")
    if trailing > 0:
        handle.seek(end)
        rest = io.BytesIO(handle.read(trailing).replace(b"\0", b" "))
        if any(lines.data_lines(comment).any() for lines in line_blocks(rest, 0, name)):
            raise MeshError(f"{name}: wrong element count: data follows the {declared} the header declares")


def check_blank_tail(handle: IO[bytes], size: int, name: str) -> None:
    """Refuse a file without header counts that ends with more than ``MAX_TRAILING_BYTES`` blank bytes."""
    if size <= MAX_TRAILING_BYTES:
        return
    handle.seek(size - MAX_TRAILING_BYTES - 1)
    if not handle.read(MAX_TRAILING_BYTES + 1).strip(_BLANK_BYTES):
        raise MeshError(f"{name}: a padded file: it ends with more than {MAX_TRAILING_BYTES} blank bytes")

