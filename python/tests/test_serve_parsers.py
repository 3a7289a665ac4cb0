"""The Serve body parsers fuzzed with Hypothesis: whatever a client sends (multipart bodies,
JSON lists, raw pixels and their query), the answer is frames or a `BadRequest` with a 4xx
status, never another exception (a 500) and never a frame over the pixel budget. Seeded by
bodies built from a real frame; no Ray cluster is needed."""

import base64
import io
import json

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from thermalloc.serve import BadRequest, PixelBudget, json_frames, multipart_frames, raw_frame

SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
BOUNDARY = "fuzz-boundary"
BUDGET = 64 * 64


def png(width=7, height=5):
    buffer = io.BytesIO()
    Image.fromarray(np.arange(width * height, dtype=np.uint16).reshape(height, width)).save(
        buffer, format="PNG"
    )
    return buffer.getvalue()


def answered(parse):
    """Frames, each within the budget, or a 4xx `BadRequest`: anything else fails."""
    try:
        frames = parse()
    except BadRequest as e:
        assert 400 <= e.status < 500, e.status
        return
    assert isinstance(frames, list)
    assert sum(f.size for f in frames) <= BUDGET


def mutated(seed: bytes, data) -> bytes:
    edits = data.draw(st.lists(st.tuples(st.integers(0, max(len(seed) - 1, 0)), st.integers(0, 255)), max_size=6))
    out = bytearray(seed)
    for at, value in edits:
        if out:
            out[at] = value
    cut = data.draw(st.one_of(st.none(), st.integers(0, len(out))))
    return bytes(out[:cut] if cut is not None else out)


def multipart_body(parts):
    return b"".join(
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="f"; filename="{i}.png"\r\n'
        f"Content-Type: image/png\r\n\r\n".encode() + p + b"\r\n"
        for i, p in enumerate(parts)
    ) + f"--{BOUNDARY}--\r\n".encode()


@SETTINGS
@given(st.data())
def test_mutated_multipart_bodies_are_frames_or_4xx(data):
    body = mutated(multipart_body([png(), png(9, 4)]), data)
    content_type = data.draw(st.sampled_from(
        [f"multipart/form-data; boundary={BOUNDARY}", "multipart/form-data", "multipart/mixed; boundary=x"]))  # fmt: skip
    answered(lambda: multipart_frames(content_type, body, PixelBudget(BUDGET, BUDGET)))


@SETTINGS
@given(st.binary(max_size=512), st.text(max_size=60))
def test_arbitrary_multipart_bodies_are_frames_or_4xx(body, content_type):
    answered(lambda: multipart_frames("multipart/" + content_type, body, PixelBudget(BUDGET, BUDGET)))


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)


@SETTINGS
@given(JSON_VALUES)
def test_arbitrary_json_is_frames_or_4xx(value):
    answered(lambda: json_frames(json.dumps(value).encode(), PixelBudget(BUDGET, BUDGET)))


@SETTINGS
@given(st.data())
def test_mutated_json_lists_are_frames_or_4xx(data):
    raw = {"data": base64.b64encode(np.zeros(12, "<u2").tobytes()).decode(), "width": 4, "height": 3, "dtype": "uint16"}
    body = json.dumps([base64.b64encode(png()).decode(), raw]).encode()
    answered(lambda: json_frames(mutated(body, data), PixelBudget(BUDGET, BUDGET)))


@SETTINGS
@given(
    st.binary(max_size=300),
    st.one_of(st.none(), st.text(max_size=6), st.integers(-5, 1 << 40)),
    st.one_of(st.none(), st.text(max_size=6), st.integers(-5, 1 << 40)),
    st.one_of(st.none(), st.sampled_from(["uint16", "uint8", "int32", ""])),
)
def test_raw_pixels_with_any_query_are_a_frame_or_4xx(body, width, height, dtype):
    answered(lambda: [raw_frame(body, width, height, dtype, BUDGET)])
