"""``python -m training train --config training/configs/<name>.toml [--resume] [--device cuda]``
``python -m training saliency --config training/configs/saliency.toml [--resume]`` (the patch
network) and ``python -m training saliency-descriptors --config
training/configs/saliency-descriptors.toml [--resume]`` (the shipped saliency network)."""

from __future__ import annotations

import argparse
import json
import sys

from pcsnet.errors import PcsnetError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, text in (
        ("train", "train PCS-Net from a TOML config"),
        ("saliency", "train the patch saliency network (paper Fig. 6) from a TOML config"),
        ("saliency-descriptors", "train the saliency network on multi-scale descriptors"),
    ):
        tr = sub.add_parser(name, help=text)
        tr.add_argument("--config", required=True)
        tr.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
        tr.add_argument("--device", default="cpu", help="cpu or cuda")
        tr.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)

    try:
        if args.command == "saliency-descriptors":
            from training.saliency_descriptors import (
                load_descriptor_config,
                train_descriptor_saliency,
            )

            cfg = load_descriptor_config(args.config)
            summary = train_descriptor_saliency(
                cfg, resume=args.resume, device=args.device, quiet=args.quiet
            )
        elif args.command == "saliency":
            from training.saliency_train import load_saliency_config, train_saliency

            cfg = load_saliency_config(args.config)
            summary = train_saliency(cfg, resume=args.resume, device=args.device, quiet=args.quiet)
        else:
            from training.train import load_config, train

            cfg = load_config(args.config)
            summary = train(cfg, resume=args.resume, device=args.device, quiet=args.quiet)
    except (OSError, ValueError, PcsnetError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        json.dumps({k: summary[k] for k in ("name", "steps", "train_seconds", "final")}, indent=1)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
