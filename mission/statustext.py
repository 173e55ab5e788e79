"""STATUSTEXT narration: ASCII text in 50-byte chunks, and their reassembly on the ground side.

MAVLink 2 carries a longer text as chunks sharing a nonzero ``id``, numbered by ``chunk_seq``;
a chunk shorter than 50 bytes ends the text.  Ground stations (and ArduPilot's own logging)
expect ASCII, and a UTF-8 character split across two chunks decodes as garbage on both sides,
so narration is made ASCII first (``≥`` → ``>=``, ``°`` → `` deg``) and split only at byte
boundaries that are character boundaries.  The receiver joins chunks by ``id`` and
``chunk_seq``, never by the decoded length, and gives up on a text whose end never came after
``timeout_s`` (it is delivered with ``[...]`` where chunks are missing).
"""

from __future__ import annotations

import unicodedata
from dataclasses import dataclass, field

__all__ = ["CHUNK_BYTES", "ascii_narration", "split_chunks", "StatusTextAssembler", "StatusText"]

CHUNK_BYTES = 50

_ASCII = {"≥": ">=", "≤": "<=", "×": "x", "°": " deg", "±": "+/-", "→": "->", "←": "<-", "µ": "u", "σ": "sigma",
          "λ": "lambda", "τ": "tau", "α": "alpha", "Δ": "d", "…": "...", "–": "-", "—": "-", "’": "'", "‘": "'",
          "“": '"', "”": '"', "·": "*", "²": "^2", "³": "^3", "√": "sqrt", "≈": "~", "≠": "!="}


def ascii_narration(text: str) -> str:
    """``text`` in ASCII: known symbols spelled out, accents dropped, anything else '?'."""
    out = []
    for ch in text:
        if ch.isascii():
            out.append(ch)
        elif ch in _ASCII:
            out.append(_ASCII[ch])
        else:
            base = unicodedata.normalize("NFKD", ch).encode("ascii", "ignore").decode()
            out.append(base or "?")
    return "".join(out)


def split_chunks(text: str, size: int = CHUNK_BYTES) -> list[bytes]:
    """UTF-8 chunks of at most ``size`` bytes, never splitting a character; a text that fills
    its last chunk exactly gets an empty chunk after it (a short chunk ends a text).  Only for
    ASCII are all chunks but the last full, as receivers expect: narrate through
    :func:`ascii_narration` first."""
    chunks: list[bytes] = []
    cur = b""
    for ch in text:
        b = ch.encode("utf-8")
        if len(cur) + len(b) > size:
            chunks.append(cur)
            cur = b""
        cur += b
    chunks.append(cur)
    if len(chunks) > 1 and len(chunks[-1]) == size:
        chunks.append(b"")
    return chunks


@dataclass(frozen=True)
class StatusText:
    """A whole narrated text from ``source`` (system, component) with its MAV_SEVERITY."""

    source: tuple[int, int]
    severity: int
    text: str
    complete: bool = True


@dataclass
class _Partial:
    severity: int
    chunks: dict[int, bytes] = field(default_factory=dict)
    last_seq: int | None = None
    updated_s: float = 0.0


def _raw_text(msg) -> bytes:
    """The text field's bytes as sent (pymavlink's ``text`` is already decoded, lossy for bad UTF-8)."""
    raw = getattr(msg, "_text_raw", None)
    if isinstance(raw, bytes | bytearray):
        return bytes(raw).split(b"\0", 1)[0]
    payload = msg.get_payload() if hasattr(msg, "get_payload") else None
    if payload and len(payload) > 1:
        return bytes(payload[1:1 + CHUNK_BYTES]).split(b"\0", 1)[0]
    return str(msg.text).encode("utf-8")


class StatusTextAssembler:
    """Joins STATUSTEXT chunks by (source, ``id``) and ``chunk_seq``; see the module docstring."""

    def __init__(self, timeout_s: float = 2.0) -> None:
        self.timeout_s = timeout_s
        self._partial: dict[tuple[int, int, int], _Partial] = {}

    @property
    def pending(self) -> bool:
        return bool(self._partial)

    def feed(self, msg, now_s: float) -> list[StatusText]:
        """Texts completed by this STATUSTEXT (and any that timed out meanwhile)."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        raw = _raw_text(msg)
        done = self.expire(now_s)
        msg_id = int(getattr(msg, "id", 0) or 0)
        if msg_id == 0:
            return done + [StatusText(src, int(msg.severity), raw.decode("utf-8", "replace"))]
        key = (*src, msg_id)
        part = self._partial.setdefault(key, _Partial(int(msg.severity)))
        seq = int(getattr(msg, "chunk_seq", 0) or 0)
        part.chunks[seq] = raw
        part.updated_s = now_s
        if len(raw) < CHUNK_BYTES:  # the end; the highest short chunk wins when chunks come out of order
            part.last_seq = seq if part.last_seq is None else max(part.last_seq, seq)
        if part.last_seq is not None and all(k in part.chunks for k in range(part.last_seq + 1)):
            del self._partial[key]
            done.append(StatusText(src, part.severity, self._join(part)))
        return done

    def expire(self, now_s: float, *, all_pending: bool = False) -> list[StatusText]:
        """Texts whose end did not come within ``timeout_s`` (every pending one with ``all_pending``)."""
        out = []
        for key, part in list(self._partial.items()):
            if all_pending or now_s - part.updated_s > self.timeout_s:
                del self._partial[key]
                out.append(StatusText(key[:2], part.severity, self._join(part), complete=False))
        return out

    @staticmethod
    def _join(part: _Partial) -> str:
        last = part.last_seq if part.last_seq is not None else max(part.chunks)
        data = b"".join(part.chunks.get(k, b"[...]") for k in range(last + 1))
        text = data.decode("utf-8", "replace")
        return text if part.last_seq is not None else text + "[...]"
