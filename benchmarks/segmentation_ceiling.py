"""How much of a survey's mIoU the terrain classifier loses, and how much its instance partition caps.

For each survey of a ``zones_heldout_eval.py --work W`` folder (``W/NAME-found-out`` beside the
bundle ``W/NAME``) it prints the survey's mIoU, the mIoU of the same instances each given its
commonest true class (:func:`perception.eval_segmentation.oracle_instance_classes`: what a
perfect classifier would reach on that partition), and the pooled per-class confusion of the
survey's classes — where the gap between the two lies::

    python benchmarks/segmentation_ceiling.py W [W2 ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mission.evaluation import labelled_segmentation
from perception.eval_segmentation import mean_iou, oracle_instance_classes
from perception.segmentation.result import N_CLASSES
from perception.types import TERRAIN_CLASSES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path, nargs="+", help="zones_heldout_eval.py --work folders")
    args = ap.parse_args()
    conf = np.zeros((N_CLASSES, N_CLASSES), np.int64)
    rows = []
    for out in sorted(o for w in args.work for o in w.glob("*-found-out")):
        maps = labelled_segmentation(out, out.with_name(out.name.removesuffix("-found-out")) / "groundtruth")
        if maps is None:
            continue
        _, classes, instances, labels = maps
        got, ceiling = mean_iou(classes, labels), mean_iou(oracle_instance_classes(instances, labels), labels)
        if got is None or ceiling is None:
            continue
        rows.append((got, ceiling))
        m = labels > 0
        np.add.at(conf, (labels[m].astype(np.int64), classes[m].astype(np.int64)), 1)
        print(f"{out.name:28s} mIoU {got:.3f}  instances given their true class {ceiling:.3f}")
    if not rows:
        where = ", ".join(map(str, args.work))
        raise SystemExit(f"no survey outputs with segmentation.npz and label images under {where}")
    got, ceiling = np.mean(rows, axis=0)
    print(f"{len(rows)} surveys: mean mIoU {got:.3f}; the same instances given their true class {ceiling:.3f}")
    names = [TERRAIN_CLASSES.get(k, str(k))[:6] for k in range(N_CLASSES)]
    print("pooled confusion, % of each true class's pixels (rows truth, columns predicted):")
    print(f"{'':>10s} " + " ".join(f"{n:>6s}" for n in names) + f" {'pixels':>10s}  pooled IoU")
    for t in range(1, N_CLASSES):
        n = conf[t].sum()
        if n:
            iou = conf[t, t] / (n + conf[:, t].sum() - conf[t, t])
            print(f"{names[t]:>10s} " + " ".join(f"{100 * conf[t, p] / n:6.0f}" for p in range(N_CLASSES))
                  + f" {n:10d}  {iou:.2f}")


if __name__ == "__main__":
    main()
