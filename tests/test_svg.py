"""The report's SVG layer: PNG rasters decode to their pixels, ticks are round numbers, paths break at
gaps, data map into the axes' box, and every text is escaped."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from colmap_rig.report import svg
from tests.svgcheck import svg_size, texts


def _decode_png(data: bytes) -> np.ndarray:
    """RGB (H, W, 3) of an 8-bit RGB PNG with filter type 0 on every row (what png_bytes writes)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, w, h = 8, b"", None, None
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        assert struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])[0] == zlib.crc32(kind + body)
        if kind == b"IHDR":
            w, h, depth, colour = struct.unpack(">IIBB", body[:10])
            assert (depth, colour) == (8, 2)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    assert np.all(rows[:, 0] == 0)
    return rows[:, 1:].reshape(h, w, 3)


def test_png_rasters_decode_to_their_pixels():
    rgb = np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    np.testing.assert_array_equal(_decode_png(svg.png_bytes(rgb)), rgb)
    with pytest.raises(ValueError, match="expected"):
        svg.png_bytes(np.zeros((4, 4)))


def test_ticks_are_round_numbers_inside_the_range():
    ticks, labels = svg.linear_ticks(-2.1, 2.1)
    assert labels == ["−2", "−1", "0", "1", "2"]
    ticks, labels = svg.linear_ticks(0.0, 0.05)
    assert ticks[0] == 0.0 and ticks[-1] <= 0.05 and 4 <= len(ticks) <= 7 and labels[1] == "0.01"
    ticks, labels = svg.linear_ticks(499_000, 501_000)
    assert labels == ["499000", "499500", "500000", "500500", "501000"]
    assert svg.linear_ticks(1.0, 1.0)[1] == []
    ticks, labels = svg.log_ticks(2000, 2e7)
    assert labels == ["10000", "10⁵", "10⁶", "10⁷"]
    assert svg.log_ticks(3.0, 40.0)[1] == ["5", "10", "20"]


def test_paths_break_where_a_value_is_missing():
    assert svg.path_data([0, 1, np.nan, 2, 3], [0, 1, 0, 2, 3]) == "M0.0,0.0 L1.0,1.0 M2.0,2.0 L3.0,3.0"
    assert svg.path_data([np.nan], [1.0]) == ""
    assert svg.segments_data([0.0], [1.0], [2.0], [3.0]) == "M0.0,1.0L2.0,3.0"


def test_colour_maps_end_on_their_anchors():
    np.testing.assert_array_equal(svg.colormap("viridis", np.array([0.0, 1.0, np.nan])),
                                  [[0x44, 0x01, 0x54], [0xfd, 0xe7, 0x25], [255, 255, 255]])
    assert svg.hex_colours(svg.colormap("RdBu_r", np.array([0.5]))) == ["#f7f6f6"]


def test_colour_maps_formed_in_chunks_interpolate_their_anchors(monkeypatch):
    """A (H, W) image coloured a few values at a time: the linear interpolation of the anchors, rounded."""
    t = np.random.default_rng(0).uniform(-0.1, 1.1, (37, 23))
    t[3, 4] = np.nan
    anchors = np.array([[(c >> 16) & 255, (c >> 8) & 255, c & 255] for c in svg._MAPS["viridis"]], dtype=float)
    pos = np.clip(np.nan_to_num(t), 0.0, 1.0) * (len(anchors) - 1)
    expected = np.stack([np.interp(pos, np.arange(len(anchors)), anchors[:, c]) for c in range(3)], axis=-1)
    expected[3, 4] = 255.0
    monkeypatch.setattr(svg, "_COLOURS_AT_ONCE", 10)
    rgb = svg.colormap("viridis", t)
    assert rgb.shape == (37, 23, 3) and rgb.dtype == np.uint8
    assert np.max(np.abs(rgb - expected)) <= 0.5 + 1e-9


def test_axes_map_data_into_their_box():
    fig = svg.Figure(400, 300)
    ax = fig.axes(50, 20, 300, 200, (0.0, 10.0), (0.0, 4.0))
    np.testing.assert_allclose(ax.px([0, 10]), [0, 300])
    np.testing.assert_allclose(ax.py([0, 4]), [200, 0])                     # y up
    down = fig.axes(50, 20, 300, 200, (0.0, 10.0), (0.0, 4.0), y_down=True)
    np.testing.assert_allclose(down.py([0, 4]), [0, 200])
    equal = fig.axes(50, 20, 300, 200, (0.0, 10.0), (0.0, 10.0), equal=True)
    assert equal.width == equal.height == 200 and equal.left == 100         # shrunk about the centre
    log = fig.axes(50, 20, 300, 200, (0.0, 1.0), (1.0, 1000.0), ylog=True)
    np.testing.assert_allclose(log.py([1, 10, 1000]), [200, 200 * 2 / 3, 0])


def test_every_text_is_escaped():
    fig = svg.Figure(300, 200)
    fig.text(150, 18, "<a & b>")
    ax = fig.axes(40, 30, 200, 120, (0, 1), (0, 1))
    ax.labels("x <px>", 'y "q"', "t&")
    ax.xticks()
    ax.line([0, 1], [0, 1])
    ax.arrows([0.5], [0.5], [0.1], [0.1])
    fig.legend(250, 30, [("<x>", "line", svg.BLUE), ("y", "ring", svg.GREY)])
    markup = fig.svg()
    assert svg_size(markup) == (300.0, 200.0)
    assert {"<a & b>", "x <px>", 'y "q"', "t&", "<x>"} <= set(texts(markup))
