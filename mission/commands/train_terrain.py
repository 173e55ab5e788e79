"""``dropzone train-terrain``: train the terrain classifier from labelled survey bundles and,
optionally, from views of the real-photo texture bank."""

from __future__ import annotations

import argparse
import json
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-terrain", help="train the terrain classifier from bundles with groundtruth/labels/")
    p.add_argument("--bundles", nargs="+", required=True, help="survey bundles carrying groundtruth/labels/")
    p.add_argument("--out", required=True, help="where to write the model (.pt)")
    p.add_argument("--frame-step", type=int, default=4, help="use every N-th frame of each bundle")
    p.add_argument("--epochs", type=int, default=300, help="full-batch training epochs")
    p.add_argument("--seed", type=int, default=0, help="torch seed")
    p.add_argument("--bank", default=None, help="data folder of the texture bank's photos (../shared/data): "
                   "adds colour-only regions cut from its train crops")
    p.add_argument("--bank-per-class", type=int, default=400, help="texture-bank regions per class")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from perception.segmentation.terrain_classifier import fit_classifier
    from perception.segmentation.training import bundle_samples

    t0 = time.perf_counter()
    feats, labels = bundle_samples(args.bundles, frame_step=args.frame_step)
    n_bank = 0
    if args.bank is not None:
        from mission.sim.texture_bank import load_bank
        from mission.sim.texture_bank.patches import bank_samples

        bf, bl = bank_samples(load_bank(args.bank, "train"), args.bank_per_class, seed=args.seed)
        feats, labels, n_bank = np.concatenate([feats, bf]), np.concatenate([labels, bl]), len(bl)
    clf, rep = fit_classifier(feats, labels, epochs=args.epochs, seed=args.seed)
    meta = {"bundles": [str(b) for b in args.bundles], "frame_step": args.frame_step, "epochs": args.epochs,
            "seed": args.seed, "bank": args.bank, "bank_regions": n_bank, "samples": rep.samples,
            "class_counts": rep.class_counts, "train_accuracy": rep.train_accuracy}
    path = clf.save(args.out, meta)
    print(json.dumps({"out": str(path), **meta, "seconds": round(time.perf_counter() - t0, 1)}))
    return 0
