"""``python -m training train --config training/configs/<name>.toml [--resume] [--device cuda]``."""

from __future__ import annotations

import argparse
import json
import sys

from pcsnet.errors import PcsnetError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train PCS-Net from a TOML config")
    tr.add_argument("--config", required=True)
    tr.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    tr.add_argument("--device", default="cpu", help="cpu or cuda")
    tr.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    from training.train import load_config, train

    try:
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
