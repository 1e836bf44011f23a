"""What the readers and writers of ``lightfit_torch.io`` share.

The decoders (``exr``, ``hdr``) raise :class:`Malformed` with a reason and the reader
(``read``) turns it into ``"<path>: <reason>"``; :func:`one_line` keeps every such message on
one line. :func:`read_at` and :class:`FileView` read a file by offset, and :data:`STDOUT_LOCK`
serialises the redirections of ``sys.stdout`` around the OpenEXR bindings (``exr``, ``write``).
"""

from __future__ import annotations

import threading
from typing import BinaryIO

__all__ = ["STDOUT_LOCK", "FileView", "Malformed", "OutOfData", "one_line", "read_at"]

# redirect_stdout swaps the process-wide sys.stdout: threads must take turns, or one thread's
# restore could leave another's buffer in place and swallow what the program prints later.
STDOUT_LOCK = threading.Lock()


class Malformed(Exception):
    """A decoding failure; the reader prefixes the path to its reason."""


class OutOfData(Exception):
    """The bytes read so far end inside a scanline; the reason applies if the file does too."""


def read_at(file: BinaryIO, offset: int, length: int) -> bytes:
    """Up to ``length`` bytes of ``file`` from ``offset`` (fewer only where the file ends)."""
    try:
        file.seek(offset)
        parts = []
        while length > 0:
            part = file.read(length)
            if not part:
                break
            parts.append(part)
            length -= len(part)
    except OSError as error:
        raise Malformed(f"cannot read file: {error.strerror or error}") from None
    return b"".join(parts)


class FileView:
    """An open file's first bytes, kept, and any others read where they are needed."""

    def __init__(self, file: BinaryIO, size: int, head: bytes) -> None:
        self.file, self.size, self.head = file, size, head

    def read(self, offset: int, length: int) -> bytes:
        """Up to ``length`` bytes from ``offset``; the kept first bytes serve where they can."""
        if offset + length <= len(self.head):
            return self.head[offset : offset + length]
        return read_at(self.file, offset, length)

    def grow_head(self) -> bool:
        """Keep four times as many first bytes; False when the whole file is kept already."""
        if len(self.head) >= self.size:
            return False
        self.head = read_at(self.file, 0, min(self.size, 4 * len(self.head)))
        return True


def one_line(text: str) -> str:
    """``text`` with every run of whitespace (newlines included) as one space, never empty."""
    return " ".join(text.split()) or "unknown error"
