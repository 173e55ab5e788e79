"""``dropzone train-terrain``: train the terrain classifier from labelled survey bundles and,
optionally, from views of the real-photo texture bank."""

from __future__ import annotations

import argparse
import json
import sys
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-terrain", help="train the terrain classifier from bundles with groundtruth/labels/")
    p.add_argument("--bundles", nargs="+", default=[], help="survey bundles carrying groundtruth/labels/ "
                   "(height cues from their true depth)")
    p.add_argument("--surveys", nargs="+", default=[], help="`dropzone survey --out` folders of such bundles: "
                   "height cues from the survey's own reconstruction, as a survey computes them")
    p.add_argument("--out", required=True, help="where to write the model (.pt)")
    p.add_argument("--frame-step", type=int, default=4, help="use every N-th frame of each bundle")
    p.add_argument("--model", choices=("mlp", "cnn"), default="mlp",
                   help="mlp: an MLP over the region descriptor; cnn: a small CNN on patches plus the descriptor")
    p.add_argument("--members", type=int, default=1,
                   help="mlp: an ensemble of this many MLPs (seeds seed, seed+1, ...)")
    p.add_argument("--epochs", type=int, default=None,
                   help="training epochs (default: 20 mini-batch epochs for cnn, 300 full-batch for mlp)")
    p.add_argument("--patch-px", type=int, default=32, help="cnn: patch side in processed pixels")
    p.add_argument("--patches", type=int, default=3, help="cnn: patches per region")
    p.add_argument("--threads", type=int, default=2, help="cnn: torch CPU threads")
    p.add_argument("--seed", type=int, default=0, help="torch seed")
    p.add_argument("--bank", default=None, help="data folder of the texture bank's photos (../shared/data): "
                   "adds colour-only regions cut from its train crops")
    p.add_argument("--depth-noise", action="store_true",
                   help="compute the height cues from true depth given the classical reconstruction's blur, "
                   "noise and holes (perception/segmentation/depth_noise.py) on 3 of 4 frames")
    p.add_argument("--bank-per-class", type=int, default=400, help="texture-bank regions per class")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from perception.segmentation.depth_noise import DepthNoise
    from perception.segmentation.terrain_classifier import PatchSpec, Samples, fit_classifier, fit_patch_classifier
    from perception.segmentation.training import bundle_samples

    t0 = time.perf_counter()
    spec = PatchSpec(args.patches, args.patch_px) if args.model == "cnn" else PatchSpec(1, 8)  # mlp: no patches
    noise = DepthNoise() if args.depth_noise else None
    if not args.bundles and not args.surveys:
        print("train-terrain: give --bundles and/or --surveys", file=sys.stderr)
        return 2
    samples = bundle_samples(args.bundles, frame_step=args.frame_step, patches=spec, seed=args.seed, depth_noise=noise,
                             surveys=args.surveys)
    n_bank = 0
    if args.bank is not None:
        from mission.sim.texture_bank import load_bank
        from mission.sim.texture_bank.patches import bank_samples

        bank = bank_samples(load_bank(args.bank, "train"), args.bank_per_class, seed=args.seed, patches=spec)
        samples, n_bank = Samples.concat([samples, bank]), len(bank.labels)
    if args.model == "cnn":
        epochs = args.epochs or 20
        clf, rep = fit_patch_classifier(samples, epochs=epochs, seed=args.seed, threads=args.threads)
    else:
        epochs = args.epochs or 300
        clf, rep = fit_classifier(samples.feats, samples.labels, epochs=epochs, seed=args.seed, members=args.members)
    meta = {"model": args.model, "bundles": [str(b) for b in args.bundles], "surveys": [str(o) for o in args.surveys],
            "frame_step": args.frame_step,
            "epochs": epochs, "patches": [spec.n_patches, spec.size_px] if args.model == "cnn" else None,
            "members": args.members if args.model == "mlp" else None,
            "seed": args.seed, "depth_noise": None if noise is None else repr(noise), "bank": args.bank,
            "bank_regions": n_bank, "samples": rep.samples,
            "class_counts": rep.class_counts, "train_accuracy": rep.train_accuracy}
    path = clf.save(args.out, meta)
    print(json.dumps({"out": str(path), **meta, "seconds": round(time.perf_counter() - t0, 1)}))
    return 0
