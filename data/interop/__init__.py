"""Interop: public datasets (ViCoS towels, COCO keypoints) to the report's layout
(``python -m data.interop.convert``)."""
