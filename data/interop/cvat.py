"""CVAT's keypoint exports: "CVAT for images 1.1" (XML, points or skeletons) and "COCO Keypoints 1.0".

XML: each ``<image name= width= height=>`` holds ``<points label= points="x,y" occluded=>`` shapes
and/or ``<skeleton>`` shapes whose ``<points>`` carry ``outside=`` too. A corner labelled
``occluded="1"`` or ``outside="1"`` is written invisible: the report labels only corners the camera
sees. COCO: one keypoint category (the skeleton), ``v`` = 0 absent, 1 occluded (both invisible
here), 2 visible; one annotation per towel. Coordinates as CVAT draws them (see
:mod:`data.interop.labeltools` for the half-pixel).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

from data.files.errors import DatasetError
from data.interop.common import Sample
from data.interop.labeltools import Corners, LabelMap, frame_roots, make_sample, read_tool_coco


def read_cvat(src: Path, labels: LabelMap, shift: float, images: Path | None = None,
              category: str | None = None) -> tuple[list[Sample], list[str]]:
    """Samples of a CVAT export (XML or COCO JSON, told apart by content) and the unlabelled images skipped."""
    if src.is_dir():
        found = sorted(src.glob("annotations.xml")) + sorted((src / "annotations").glob("*.json"))
        if len(found) != 1:
            raise DatasetError(f"{src}: expected annotations.xml or one annotations/*.json of a CVAT export "
                               f"(found {len(found)}); pass the file itself")
        src = found[0]
    head = src.read_bytes()[:256].lstrip()
    if head.startswith(b"<"):
        return read_cvat_xml(src, labels, shift, images)
    return read_tool_coco(src, labels, shift, images, category)


def _float(text: str | None, where: str) -> float:
    try:
        v = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise DatasetError(f"{where}: {text!r} is not a finite number")
    return v


def _xy(text: str | None, where: str) -> list[tuple[float, float]]:
    """``"x1,y1;x2,y2"`` -> [(x1, y1), ...]."""
    out = []
    for pair in (text or "").split(";"):
        xy = pair.split(",")
        if len(xy) != 2:
            raise DatasetError(f"{where}: points {text!r} must be x,y pairs separated by ';'")
        out.append((_float(xy[0], where), _float(xy[1], where)))
    return out


def _add_points(el: ET.Element, corners: Corners, labels: LabelMap, where: str) -> None:
    label = el.get("label", "")
    pts = _xy(el.get("points"), f"{where}: points {label!r}")
    if len(pts) != 1:
        raise DatasetError(f"{where}: a points shape labelled {label!r} holds {len(pts)} points; draw one point "
                           f"per corner (several would be several towels)")
    hidden = el.get("occluded") == "1" or el.get("outside") == "1"
    (x, y), = pts
    color = labels.color(label, where)
    corners.add(color, None if hidden else y, None if hidden else x, label)


def read_cvat_xml(path: Path, labels: LabelMap, shift: float, images: Path | None = None
                  ) -> tuple[list[Sample], list[str]]:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise DatasetError(f"{path}: not a readable CVAT XML file ({e})") from e
    if root.tag != "annotations":
        raise DatasetError(f"{path}: root element <{root.tag}>, expected <annotations> (CVAT for images 1.1)")
    if root.find("track") is not None:
        raise DatasetError(f"{path}: holds <track> elements (CVAT for video); export as 'CVAT for images 1.1'")
    roots = frame_roots(path, images)
    samples, skipped = [], []
    for k, im in enumerate(root.iter("image")):
        name = im.get("name")
        if not name:
            raise DatasetError(f"{path}: <image> number {k} has no name")
        where = f"{path}: image {name!r}"
        corners = Corners(where)
        skeletons = im.findall("skeleton")
        if len(skeletons) > 1:
            raise DatasetError(f"{where}: {len(skeletons)} skeletons; one towel per image")
        for el in im.findall("points"):
            _add_points(el, corners, labels, where)
        for sk in skeletons:
            for el in sk.findall("points"):
                _add_points(el, corners, labels, where)
        if corners.empty:
            skipped.append(name)
            continue
        w, h = im.get("width"), im.get("height")
        size = (int(_float(w, where)), int(_float(h, where))) if w and h else None
        samples.append(make_sample(path, name, corners, shift, roots, size))
    return samples, skipped
