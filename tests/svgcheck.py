"""Checks of the report's SVG figures: well-formed XML, a size, every embedded raster a PNG."""

from __future__ import annotations

import base64
import re
import struct
import xml.etree.ElementTree as ET

SVG = "{http://www.w3.org/2000/svg}"
PNG_URI = "data:image/png;base64,"


def png_size(png: bytes) -> tuple[int, int]:
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[12:16] == b"IHDR"
    return struct.unpack(">II", png[16:24])


def svg_size(svg: str) -> tuple[float, float]:
    """(width, height) of one figure's SVG markup, after parsing it as XML and decoding its rasters."""
    root = ET.fromstring(svg)
    assert root.tag == SVG + "svg"
    for image in root.iter(SVG + "image"):
        href = image.get("href")
        assert href.startswith(PNG_URI)
        assert min(png_size(base64.b64decode(href[len(PNG_URI):], validate=True))) >= 1
    return float(root.get("width")), float(root.get("height"))


def page_figures(page: str) -> list[str]:
    """The SVG markup of every figure of a report page, in order."""
    return re.findall(r'<figure id="[^"]+"><h3>.*?</h3>(<svg .*?</svg>)<figcaption>', page, re.S)


def texts(svg: str) -> list[str]:
    """Every text of a figure."""
    return ["".join(t.itertext()) for t in ET.fromstring(svg).iter(SVG + "text")]
