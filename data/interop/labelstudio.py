"""Label Studio's keypoint exports: its JSON export (tasks with ``keypointlabels`` results) and its COCO export.

JSON: a list of tasks ``{"data": {"image": URL}, "annotations": [{"result": [...]}]}``; each
``keypointlabels`` result has ``value.x``/``value.y`` in percent of ``original_width``/``original_height``
and one label. The newest annotation of a task that was not cancelled is read (Label Studio's own
converters do the same); results of other types (rectangles, choices) are ignored. COCO: one
``"default"`` category whose ``keypoints`` are the labels that have a ``model_index`` in the
labelling configuration, coordinates rounded to whole pixels by Label Studio; it keeps one point per
label, so a second towel cannot be seen there (the JSON export refuses it).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from data.files.errors import DatasetError
from data.interop.common import Sample
from data.interop.labeltools import Corners, LabelMap, frame_roots, make_sample, read_tool_coco


def read_labelstudio(src: Path, labels: LabelMap, shift: float, images: Path | None = None,
                     category: str | None = None) -> tuple[list[Sample], list[str]]:
    """Samples of a Label Studio export (JSON or COCO, told apart by content) and the unlabelled tasks skipped."""
    if src.is_dir():
        found = sorted(src.glob("result.json"))
        if not found:
            raise DatasetError(f"{src}: no result.json of a Label Studio COCO export; pass the export file itself")
        src = found[0]
    try:
        data = json.loads(src.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{src}: cannot read it as JSON ({e})") from e
    if isinstance(data, dict) and "images" in data:
        return read_tool_coco(src, labels, shift, images, category)
    if isinstance(data, dict):  # one task exported on its own
        data = [data]
    if not isinstance(data, list):
        raise DatasetError(f"{src}: expected a list of Label Studio tasks, got {type(data).__name__}")
    return read_tasks(src, data, labels, shift, images)


def _image_url(task: dict, where: str) -> str:
    d = task.get("data")
    if not isinstance(d, dict):
        raise DatasetError(f"{where}: no 'data' object")
    if isinstance(d.get("image"), str):
        return d["image"]
    urls = [v for v in d.values() if isinstance(v, str)]
    if len(urls) != 1:
        raise DatasetError(f"{where}: cannot tell which of the task's data fields is the image ({sorted(d)})")
    return urls[0]


def _latest(task: dict, where: str) -> dict | None:
    anns = task.get("annotations", task.get("completions"))
    if anns is None:
        raise DatasetError(f"{where}: no 'annotations' list; export with annotations, not only tasks")
    if not isinstance(anns, list):
        raise DatasetError(f"{where}: 'annotations' is not a list")
    kept = [a for a in anns if isinstance(a, dict) and not (a.get("was_cancelled") or a.get("skipped"))]
    if not kept:
        return None
    return max(kept, key=lambda a: (str(a.get("created_at", "")), str(a.get("id", ""))))


def _percent(value: dict, key: str, where: str) -> float:
    v = value.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise DatasetError(f"{where}: value.{key} must be a number (percent of the image), got {v!r}")
    return float(v)


def read_tasks(path: Path, tasks: list, labels: LabelMap, shift: float, images: Path | None = None
               ) -> tuple[list[Sample], list[str]]:
    roots = frame_roots(path, images)
    samples, skipped = [], []
    for k, task in enumerate(tasks):
        if not isinstance(task, dict):
            raise DatasetError(f"{path}: task [{k}] is not an object")
        where = f"{path}: task {task.get('id', k)!r}"
        url = _image_url(task, where)
        ann = _latest(task, where)
        results = [r for r in (ann or {}).get("result", []) or [] if isinstance(r, dict)
                   and r.get("type") in ("keypointlabels", "keypoint")]
        if not results:
            skipped.append(url)
            continue
        where = f"{where} ({url})"
        corners, size = Corners(where), None
        for r in results:
            value = r.get("value")
            if not isinstance(value, dict):
                raise DatasetError(f"{where}: result {r.get('id')!r} has no 'value' object")
            names = value.get("keypointlabels") or []
            if len(names) != 1:
                raise DatasetError(f"{where}: result {r.get('id')!r} has {len(names)} labels; a corner needs exactly "
                                   f"one (KeyPointLabels with one label per point)")
            if r.get("image_rotation"):
                raise DatasetError(f"{where}: the image was rotated in Label Studio ({r['image_rotation']} deg); "
                                   f"label it unrotated")
            w, h = r.get("original_width"), r.get("original_height")
            if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
                raise DatasetError(f"{where}: result {r.get('id')!r} lacks original_width/original_height")
            if size is not None and size != (w, h):
                raise DatasetError(f"{where}: results disagree on the image size ({size} and {(w, h)})")
            size = (w, h)
            x, y = _percent(value, "x", where) / 100 * w, _percent(value, "y", where) / 100 * h
            corners.add(labels.color(names[0], where), y, x, names[0])
        samples.append(make_sample(path, url, corners, shift, roots, size))
    return samples, skipped
