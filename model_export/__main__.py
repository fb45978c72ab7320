"""``python -m model_export --checkpoint CKPT --out models/pcsnet-uniform.onnx``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def example_patches(checkpoint: str, count: int = 16):
    """Patches of the shipped example scan, cut as the pipeline cuts them, for the parity
    check on real data."""
    from pcsnet.io import read_points
    from pcsnet.patches import extract_patches, fps_seeds, voronoi_assign
    from pcsnet.sampling import unit_sphere_frame
    from training.checkpoint import read_checkpoint

    n = read_checkpoint(checkpoint)["model_config"]["n"]
    cloud = read_points(Path(__file__).resolve().parents[1] / "examples" / "torus_scan.ply").points
    unit = unit_sphere_frame(cloud).forward(cloud)
    seeds = fps_seeds(unit, count, 0)
    labels = voronoi_assign(unit, unit[seeds])
    return extract_patches(unit, unit[seeds], labels, n, 0)[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m model_export", description=__doc__)
    from model_export.export import export, export_arguments, load_checkpoint, run_export

    export_arguments(p)
    p.add_argument("--mode", default="uniform", choices=["uniform", "adaptive"])
    p.add_argument("--temperature", type=float, default=0.1)
    p.add_argument("--hard", action="store_true", help="one-hot argmax of S instead of softmax")
    args = p.parse_args(argv)

    def steps() -> dict:
        meta = export(
            args.checkpoint,
            args.out,
            mode=args.mode,
            temperature=args.temperature,
            hard=args.hard,
            real_patches=example_patches(args.checkpoint),
        )
        if args.weights_out:
            from dataclasses import asdict

            from training.checkpoint import save_checkpoint

            net, state = load_checkpoint(args.checkpoint)
            save_checkpoint(
                args.weights_out,
                {
                    "model": net.state_dict(),
                    "model_config": asdict(net.cfg),
                    "config": state.get("config"),
                    "step": state.get("step"),
                },
            )
        if args.card:
            from model_export.card import write_card

            title = f"PCS-Net {args.mode} model"
            write_card(Path(args.out).with_suffix(".md"), Path(args.checkpoint).parent, meta, title)
        return meta

    return run_export(args.out, steps, ("n", "m", "parity_max_abs", "bytes", "sha256"))


if __name__ == "__main__":
    sys.exit(main())
