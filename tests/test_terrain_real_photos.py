"""The shipped terrain classifier on real photos it was not trained on (issue 18).

The held-out ("test") crops of ``mission/sim/texture_bank/crops.json`` come from photos no
training crop uses (brighton_beach frame 13, caliterra frame 24).  Each photo goes through the
classical segmentation backend exactly as a survey frame does (working resolution, region
proposals, shipped classifier) and each labelled crop is scored by the class most of its pixels
get.  Chance over the crops' classes is well below what is asserted.
"""

from __future__ import annotations

import json
from collections import Counter

import cv2
import numpy as np

from mission.sim.texture_bank.bank import CROPS_JSON
from perception.config import SegmentationConfig
from perception.segmentation.classical import ClassicalBackend
from perception.types import Frame


def test_shipped_model_classifies_held_out_real_crops_better_than_chance(shared_data) -> None:
    crops = [c for c in json.loads(CROPS_JSON.read_text())["crops"] if c["split"] == "test"]
    backend = ClassicalBackend(SegmentationConfig())  # shipped weights
    hits, per_class = 0, Counter()
    for (name, index) in sorted({(c["set"], c["frame"]) for c in crops}):
        bgr = cv2.imread(str(shared_data / name / "frames" / f"{index:06d}.jpg"))
        assert bgr is not None, f"{name} frame {index} unreadable"
        frame = Frame(index, 0.0, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        cls = backend.segment([frame]).class_map(0)
        sy, sx = cls.shape[0] / bgr.shape[0], cls.shape[1] / bgr.shape[1]
        for c in (c for c in crops if (c["set"], c["frame"]) == (name, index)):
            x, y, w, h = c["rect"]
            r0, c0 = int(y * sy), int(x * sx)
            win = cls[r0:max(int((y + h) * sy), r0 + 1), c0:max(int((x + w) * sx), c0 + 1)]
            got = int(np.bincount(win.reshape(-1), minlength=11).argmax())
            hits += got == c["class"]
            per_class[c["class"]] += 1
    n = len(crops)
    chance = max(per_class.values()) / n  # always answering the commonest class
    assert n >= 15 and len(per_class) >= 6
    print(f"{hits}/{n} held-out real crops right (chance {chance:.2f})")
    assert hits / n >= max(2 * chance, 0.4), f"{hits}/{n} crops right (chance {chance:.2f})"
