"""CVAT and Label Studio keypoint exports into the report's layout (data.interop.convert --from cvat|labelstudio).

Each export is written the way the tool writes it: CVAT for images 1.1 (an <annotations> XML with <meta>,
<image> elements holding <points> shapes or a <skeleton>), CVAT's COCO Keypoints 1.0 (annotations/
person_keypoints_default.json beside images/default/), Label Studio's JSON export (tasks whose
keypointlabels results give x, y in percent of original_width/height, images under /data/upload/<project>/
with an 8-hex prefix) and its COCO export (result.json, one "default" category with id 0, images/).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from data.files.images import read_raw_array, write_depth_tif, write_rgb_png
from data.files.labels import COLORS, read_corners_csv
from data.interop import convert

H, W = 48, 64
# tool coordinates (x, y), (0, 0) at the image's top-left corner; one corner per colour, blue occluded in CVAT
TOOL_XY = {"red": (10.5, 8.5), "green": (50.25, 9.5), "yellow": (52.5, 40.0), "blue": (12.0, 38.5)}


def frames(folder: Path, names: list[str]) -> None:
    """An RGB PNG and a uint16 mm depth TIFF per frame name."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(names):
        rgb = np.full((H, W, 3), 60 + 10 * i, np.uint8)
        write_rgb_png(folder / f"{n}.png", rgb)
        depth = np.full((H, W), 0.8 + 0.01 * i, np.float32)
        write_depth_tif(folder / f"{n}.tif", depth)


def run(*args) -> int:
    return convert.main([*map(str, args), "--no_progress"])


def csv_points(out: Path, name: str) -> dict[str, np.ndarray]:
    """{colour: (row, col)} of a written sample, NaN when invisible (either split folder)."""
    hits = list(out.glob(f"*_dataset/{name}.csv"))
    assert len(hits) == 1, hits
    names, pts = read_corners_csv(hits[0], shape=None)
    return dict(zip(names, pts))


def index(x: float, y: float, shift: float = -0.5) -> np.ndarray:
    return np.array([y + shift, x + shift])


# --- CVAT for images 1.1 ------------------------------------------------------------------------------
CVAT_META = """  <version>1.1</version>
  <meta>
    <job>
      <id>7</id><size>2</size><mode>annotation</mode>
      <labels>
        <label><name>red</name><color>#ff0000</color><type>points</type><attributes></attributes></label>
        <label><name>green</name><color>#00ff00</color><type>points</type><attributes></attributes></label>
        <label><name>yellow</name><color>#ffff00</color><type>points</type><attributes></attributes></label>
        <label><name>blue</name><color>#0000ff</color><type>points</type><attributes></attributes></label>
      </labels>
    </job>
    <dumped>2026-12-01 10:00:00.000000+00:00</dumped>
  </meta>
"""


def cvat_points(label: str, x: float, y: float, occluded: int = 0) -> str:
    return (f'    <points label="{label}" source="manual" occluded="{occluded}" points="{x:.2f},{y:.2f}" '
            f'z_order="0">\n    </points>\n')


def cvat_xml(images: list[str]) -> str:
    return '<?xml version="1.0" encoding="utf-8"?>\n<annotations>\n' + CVAT_META + "".join(images) + "</annotations>\n"


def cvat_image(i: int, name: str, body: str) -> str:
    return f'  <image id="{i}" name="{name}" width="{W}" height="{H}">\n{body}  </image>\n'


def cvat_skeleton(points: dict[str, tuple[float, float]], outside: set[str] = frozenset()) -> str:
    inner = "".join(f'      <points label="{c}" source="manual" outside="{int(c in outside)}" occluded="0" '
                    f'points="{x:.2f},{y:.2f}">\n      </points>\n' for c, (x, y) in points.items())
    return f'    <skeleton label="towel" source="manual" z_order="0">\n{inner}    </skeleton>\n'


@pytest.fixture
def cvat_export(tmp_path) -> Path:
    frames(tmp_path / "export", ["image0", "image1", "image2"])
    body0 = "".join(cvat_points(c, *xy, occluded=int(c == "blue")) for c, xy in TOOL_XY.items())
    body1 = cvat_skeleton(TOOL_XY, outside={"yellow"})
    xml = cvat_xml([cvat_image(0, "image0.png", body0), cvat_image(1, "image1.png", body1),
                    cvat_image(2, "image2.png", "")])  # image2: never labelled
    (tmp_path / "export" / "annotations.xml").write_text(xml)
    return tmp_path / "export" / "annotations.xml"


def test_cvat_xml_points_and_skeleton(cvat_export, tmp_path, capsys):
    out = tmp_path / "out"
    assert run(cvat_export, "--from", "cvat", "--to", "report", "--out", out, "--split", "1") == 0
    p0, p1 = csv_points(out, "image0"), csv_points(out, "image1")
    for c in ("red", "green", "yellow"):
        np.testing.assert_allclose(p0[c], index(*TOOL_XY[c]), atol=0.006)
    assert np.isnan(p0["blue"]).all()  # occluded="1": not a visible corner
    assert np.isnan(p1["yellow"]).all()  # outside="1" in the skeleton
    np.testing.assert_allclose(p1["blue"], index(*TOOL_XY["blue"]), atol=0.006)
    depth = read_raw_array(out / "train_dataset" / "image0.tif")
    assert depth.shape == (H, W) and int(depth[0, 0]) == 800  # the same-stem TIFF became the sample's depth
    printed = capsys.readouterr().out
    assert "wrote 2 train, 0 val samples" in printed
    assert "skipped 1 images without any corner label (image2.png)" in printed
    assert not list(out.glob("*_dataset/image2.*"))


def test_pixel_origin_center_keeps_coordinates(cvat_export, tmp_path):
    out = tmp_path / "out"
    assert run(cvat_export, "--from", "cvat", "--to", "report", "--out", out, "--pixel_origin", "center") == 0
    np.testing.assert_allclose(csv_points(out, "image0")["red"], index(*TOOL_XY["red"], shift=0.0), atol=0.006)


def test_labels_flag_maps_a_labs_names(tmp_path):
    frames(tmp_path, ["image0"])
    names = {"red": "top_left", "green": "top_right", "yellow": "bottom_right", "blue": "bottom_left"}
    body = "".join(cvat_points(names[c], *xy) for c, xy in TOOL_XY.items())
    (tmp_path / "annotations.xml").write_text(cvat_xml([cvat_image(0, "image0.png", body)]))
    out = tmp_path / "out"
    assert run(tmp_path / "annotations.xml", "--from", "cvat", "--to", "report", "--out", out) == 2  # unknown names
    assert not out.exists() or not any(out.rglob("*.csv"))
    assert run(tmp_path / "annotations.xml", "--from", "cvat", "--to", "report", "--out", out,
               "--labels", "top_left,top_right,bottom_right,bottom_left") == 0
    pts = csv_points(out, "image0")
    for c in COLORS:
        np.testing.assert_allclose(pts[c], index(*TOOL_XY[c]), atol=0.006)


# --- CVAT COCO Keypoints 1.0 --------------------------------------------------------------------------
def cvat_coco(tmp_path: Path, extra_annotation: bool = False) -> Path:
    frames(tmp_path / "images" / "default", ["image0", "image1"])
    kps = [TOOL_XY[c] for c in COLORS]
    ann0 = [v for (x, y) in kps for v in (x, y, 2)]
    ann0[3 * 3 + 2] = 1  # blue occluded
    ann1 = [v for (x, y) in kps for v in (x, y, 2)]
    ann1[3 * 1:3 * 1 + 3] = [0, 0, 0]  # green absent ("outside")
    common = {"category_id": 1, "segmentation": [], "area": 1323.0, "bbox": [10.5, 8.5, 42.0, 31.5], "iscrowd": 0,
              "attributes": {"occluded": False}}
    anns = [{"id": 1, "image_id": 1, **common, "keypoints": ann0, "num_keypoints": 4},
            {"id": 2, "image_id": 2, **common, "keypoints": ann1, "num_keypoints": 3}]
    if extra_annotation:
        anns.append({**anns[0], "id": 3})
    doc = {"licenses": [{"name": "", "id": 0, "url": ""}],
           "info": {"contributor": "", "date_created": "", "description": "", "url": "", "version": "", "year": ""},
           "categories": [{"id": 1, "name": "towel", "supercategory": "", "keypoints": list(COLORS),
                           "skeleton": [[1, 2], [2, 3], [3, 4], [4, 1]]}],
           "images": [{"id": i + 1, "width": W, "height": H, "file_name": f"image{i}.png", "license": 0,
                       "flickr_url": "", "coco_url": "", "date_captured": 0} for i in range(2)],
           "annotations": anns}
    (tmp_path / "annotations").mkdir()
    path = tmp_path / "annotations" / "person_keypoints_default.json"
    path.write_text(json.dumps(doc))
    return path


def test_cvat_coco_keypoints(tmp_path):
    src = cvat_coco(tmp_path)
    out = tmp_path / "out"
    assert run(src, "--from", "cvat", "--to", "report", "--out", out) == 0  # images found under images/default
    p0, p1 = csv_points(out, "image0"), csv_points(out, "image1")
    np.testing.assert_allclose(p0["red"], index(*TOOL_XY["red"]), atol=0.006)
    assert np.isnan(p0["blue"]).all()  # v = 1: labelled but occluded
    assert np.isnan(p1["green"]).all()  # v = 0
    np.testing.assert_allclose(p1["blue"], index(*TOOL_XY["blue"]), atol=0.006)


# --- Label Studio JSON --------------------------------------------------------------------------------
def ls_result(rid: str, label: str, x: float, y: float) -> dict:
    return {"id": rid, "type": "keypointlabels", "from_name": "kp", "to_name": "image", "origin": "manual",
            "original_width": W, "original_height": H, "image_rotation": 0,
            "value": {"x": x / W * 100, "y": y / H * 100, "width": 0.75, "keypointlabels": [label]}}


def ls_task(tid: int, image: str, results: list[dict], cancelled_older: bool = False) -> dict:
    anns = [{"id": 100 + tid, "completed_by": 1, "result": results, "was_cancelled": False, "ground_truth": False,
             "created_at": "2026-12-02T10:00:00.000000Z", "updated_at": "2026-12-02T10:00:00.000000Z",
             "lead_time": 12.5, "task": tid, "project": 3}]
    if cancelled_older:  # a newer annotation that was cancelled, and an older one: the older one counts
        anns.append({**anns[0], "id": 200 + tid, "result": [], "was_cancelled": True,
                     "created_at": "2026-12-03T10:00:00.000000Z"})
    return {"id": tid, "annotations": anns, "drafts": [], "predictions": [], "data": {"image": image},
            "meta": {}, "created_at": "2026-12-01T09:00:00.000000Z", "updated_at": "2026-12-02T10:00:00.000000Z",
            "inner_id": tid, "total_annotations": 1, "cancelled_annotations": 0, "total_predictions": 0,
            "comment_count": 0, "unresolved_comment_count": 0, "last_comment_updated_at": None, "project": 3,
            "updated_by": 1, "comment_authors": []}


def ls_upload(tmp_path: Path, names: list[str]) -> Path:
    """The frames as Label Studio keeps uploads: <8 hex>-<name>, beside same-stem depth TIFFs."""
    folder = tmp_path / "upload"
    frames(folder, names)
    for i, n in enumerate(names):
        (folder / f"{n}.png").rename(folder / f"{i:08x}-{n}.png")
    return folder


def test_labelstudio_json(tmp_path, capsys):
    folder = ls_upload(tmp_path, ["image0", "image1", "image2"])
    t0 = ls_task(1, "/data/upload/3/00000000-image0.png",
                 [ls_result(f"r{k}", c, *TOOL_XY[c]) for k, c in enumerate(("red", "green", "yellow"))])
    t1 = ls_task(2, "/data/upload/3/00000001-image1.png",
                 [ls_result(f"s{k}", c, *TOOL_XY[c]) for k, c in enumerate(COLORS)], cancelled_older=True)
    t2 = ls_task(3, "/data/upload/3/00000002-image2.png", [])
    src = tmp_path / "project-3-at-2026-12-02-10-00-abcdef12.json"
    src.write_text(json.dumps([t0, t1, t2]))
    out = tmp_path / "out"
    assert run(src, "--from", "labelstudio", "--to", "report", "--out", out, "--images", folder) == 0
    p0, p1 = csv_points(out, "image0"), csv_points(out, "image1")
    np.testing.assert_allclose(p0["green"], index(*TOOL_XY["green"]), atol=0.006)
    assert np.isnan(p0["blue"]).all()  # not placed: invisible
    np.testing.assert_allclose(p1["blue"], index(*TOOL_XY["blue"]), atol=0.006)
    depth = read_raw_array(next(out.glob("*_dataset/image0.tif")))
    assert int(depth[0, 0]) == 800  # image0.tif, found without the upload prefix
    assert "skipped 1 images" in capsys.readouterr().out


def test_labelstudio_coco(tmp_path):
    frames(tmp_path / "images", ["ab12cd34-image0"])
    kp = [int(round(v)) for c in COLORS for v in (*TOOL_XY[c], 2)]
    kp[3 * 2:3 * 2 + 3] = [0, 0, 0]
    doc = {"images": [{"width": W, "height": H, "id": 0, "file_name": "images/ab12cd34-image0.png"}],
           "categories": [{"id": 0, "name": "default", "supercategory": "default", "keypoints": list(COLORS),
                           "skeleton": []}],
           "annotations": [{"id": 0, "image_id": 0, "category_id": 0, "keypoints": kp, "num_keypoints": 3,
                            "bbox": [10, 8, 40, 30], "iscrowd": 0}],
           "info": {"year": 2026, "version": "1.0", "description": "", "contributor": "Label Studio", "url": "",
                    "date_created": "2026-12-02 10:00:00"}}
    (tmp_path / "result.json").write_text(json.dumps(doc))
    out = tmp_path / "out"
    assert run(tmp_path / "result.json", "--from", "labelstudio", "--to", "report", "--out", out) == 0
    pts = csv_points(out, "image0")
    np.testing.assert_allclose(pts["green"], index(round(TOOL_XY["green"][0]), round(TOOL_XY["green"][1])),
                               atol=0.006)
    assert np.isnan(pts["yellow"]).all()


# --- refusals: one line naming the file, nothing written ---------------------------------------------------
def refused(capsys, *args) -> str:
    out = Path(args[args.index("--out") + 1])
    assert run(*args) == 2
    assert not out.exists() or not any(out.rglob("*.*")), "a refused conversion wrote files"
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    return err


def test_two_towels_are_refused(tmp_path, capsys):
    frames(tmp_path, ["image0"])
    xml = tmp_path / "two.xml"
    xml.write_text(cvat_xml([cvat_image(0, "image0.png", cvat_skeleton(TOOL_XY) + cvat_skeleton(TOOL_XY))]))
    assert "2 skeletons" in refused(capsys, xml, "--from", "cvat", "--to", "report", "--out", tmp_path / "o1")
    dup = tmp_path / "dup.xml"
    body = "".join(cvat_points(c, *xy) for c, xy in TOOL_XY.items()) + cvat_points("red", 30, 30)
    dup.write_text(cvat_xml([cvat_image(0, "image0.png", body)]))
    err = refused(capsys, dup, "--from", "cvat", "--to", "report", "--out", tmp_path / "o2")
    assert str(dup) in err and "two points labelled 'red'" in err
    coco = cvat_coco(tmp_path / "c", extra_annotation=True)
    err = refused(capsys, coco, "--from", "cvat", "--to", "report", "--out", tmp_path / "o3")
    assert "two 'towel' annotations" in err and "image0.png" in err
    ls = tmp_path / "ls.json"
    res = [ls_result("a", "red", 5, 5), ls_result("b", "red", 40, 30)]
    ls.write_text(json.dumps([ls_task(1, "image0.png", res)]))
    assert "two points labelled 'red'" in refused(capsys, ls, "--from", "labelstudio", "--to", "report",
                                                  "--out", tmp_path / "o4")


def test_unknown_label_missing_frame_and_wrong_size_are_refused(tmp_path, capsys):
    frames(tmp_path, ["image0", "image1"])
    ls = tmp_path / "ls.json"
    ls.write_text(json.dumps([ls_task(1, "image0.png", [ls_result("a", "Corner", 5, 5)])]))
    err = refused(capsys, ls, "--from", "labelstudio", "--to", "report", "--out", tmp_path / "o1")
    assert str(ls) in err and "unknown label 'Corner'" in err and "--labels" in err
    gone = tmp_path / "gone.json"
    gone.write_text(json.dumps([ls_task(1, "nowhere.png", [ls_result("a", "red", 5, 5)])]))
    err = refused(capsys, gone, "--from", "labelstudio", "--to", "report", "--out", tmp_path / "o2")
    assert "'nowhere.png'" in err and "frame not found" in err
    # the export says 64x48; image1 is made 32x24: the second frame fails after the first was fine
    write_rgb_png(tmp_path / "image1.png", np.zeros((24, 32, 3), np.uint8))
    (tmp_path / "image1.tif").unlink()
    body = "".join(cvat_points(c, *xy) for c, xy in TOOL_XY.items())
    xml = tmp_path / "size.xml"
    xml.write_text(cvat_xml([cvat_image(0, "image0.png", body), cvat_image(1, "image1.png", body)]))
    err = refused(capsys, xml, "--from", "cvat", "--to", "report", "--out", tmp_path / "o3")
    assert "image1.png" in err and "64x48" in err and "32x24" in err


def test_bad_cvat_xml_is_one_line(tmp_path, capsys):
    bad = tmp_path / "annotations.xml"
    bad.write_text("<annotations><image name='a.png'")
    assert str(bad) in refused(capsys, bad, "--from", "cvat", "--to", "report", "--out", tmp_path / "o")
