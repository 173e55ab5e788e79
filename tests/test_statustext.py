"""Narration chunks: ASCII, never split inside a character, reassembled by id and chunk_seq."""

from __future__ import annotations

from mission.mavlink_env import mavlink2 as mavlink
from mission.statustext import CHUNK_BYTES, StatusTextAssembler, ascii_narration, split_chunks

SENDER = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)


def _wire(severity: int, text: str, msg_id: int) -> list:
    """STATUSTEXT messages as a receiver decodes them off the wire."""
    chunks = split_chunks(text)
    parser = mavlink.MAVLink(None)
    return [parser.decode(bytearray(SENDER.statustext_encode(severity, c, msg_id if len(chunks) > 1 else 0, k)
                                    .pack(SENDER))) for k, c in enumerate(chunks)]


def test_ascii_narration_spells_out_symbols():
    assert ascii_narration("inliers ≥ 0.5 × 3, 12.5° off — résumé") == "inliers >= 0.5 x 3, 12.5 deg off - resume"
    assert ascii_narration("plain").isascii() and ascii_narration("雪").isascii()


def test_chunks_never_split_a_character_and_a_full_last_chunk_is_terminated():
    text = "é" * 40  # 80 bytes of 2-byte characters
    chunks = split_chunks(text)
    assert all(len(c) <= CHUNK_BYTES for c in chunks) and b"".join(chunks).decode() == text
    for c in chunks:
        c.decode("utf-8")  # each chunk is valid UTF-8 on its own
    assert split_chunks("a" * 100) == [b"a" * 50, b"a" * 50, b""]
    assert split_chunks("a" * 49) == [b"a" * 49]


def test_multi_chunk_text_reassembles_in_any_order():
    text = ascii_narration("scale unobservable: inlier ratio 0.0035 < 0.5, residual RMS 16.6 m ≥ 3 × noise; "
                           "gravity check off by 12.5° — need motion on ≥ 2 axes")
    msgs = _wire(mavlink.MAV_SEVERITY_ERROR, text, 4242)
    assert len(msgs) >= 3
    for order in (msgs, msgs[::-1], msgs[1:] + msgs[:1]):
        asm = StatusTextAssembler()
        done = [t for m in order for t in asm.feed(m, 0.0)]
        assert [d.text for d in done] == [text] and done[0].complete and done[0].severity == 3
        assert not asm.pending


def test_texts_from_different_ids_do_not_mix():
    a, b = _wire(6, "A" * 70, 1), _wire(6, "B" * 70, 2)
    asm = StatusTextAssembler()
    done = [t.text for m in (a[0], b[0], b[1], a[1]) for t in asm.feed(m, 0.0)]
    assert done == ["B" * 70, "A" * 70]


def test_a_text_whose_end_never_comes_is_delivered_marked_after_the_timeout():
    msgs = _wire(4, "x" * 120, 9)
    asm = StatusTextAssembler(timeout_s=2.0)
    assert asm.feed(msgs[0], 0.0) == [] and asm.feed(msgs[1], 0.5) == []
    assert asm.expire(1.0) == []
    late = asm.expire(3.0)
    assert len(late) == 1 and not late[0].complete and late[0].text == "x" * 100 + "[...]"


def test_single_chunk_text():
    (m,) = _wire(6, "dropzone 1: DONE: done", 0)
    assert [t.text for t in StatusTextAssembler().feed(m, 0.0)] == ["dropzone 1: DONE: done"]
