"""Turn a training checkpoint into shippable weights: no optimizer state, the keep rule
decided on validation pairs written into the network's configuration, and a record of how
the weights were made.

  python -m mgnet_hloc.training.export --checkpoint outputs/train/best.pt \
      --output mgnet_hloc/weights/mgnet_default.pt --keep_score adaptive --keep_threshold 0.5 \
      --made_by "python -m mgnet_hloc.training.train ..."
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from .. import logger
from ..checkpoint import model_from_checkpoint, save_checkpoint
from ..cli import entry_point, make_parser
from ..model import KEEP_SCORES, MGNet
from ..validation import model_conf_problems


def main(
    checkpoint: Path,
    output: Path,
    keep_score: str | None = None,
    keep_threshold: float | None = None,
    made_by: str | None = None,
) -> Path:
    """Write `output` from `checkpoint` (weights_only in both directions)."""
    trained, ckpt = model_from_checkpoint(Path(checkpoint))
    conf = dict(trained.conf)
    if keep_score is not None:
        conf["keep_score"] = keep_score
    if keep_threshold is not None:
        conf["keep_threshold"] = float(keep_threshold)
    problems = model_conf_problems(conf)
    if problems:
        raise ValueError(f"Cannot export {checkpoint}: " + "; ".join(problems))
    model = MGNet(conf)  # checks the keep score
    model.load_state_dict(trained.state_dict())
    metadata = dict(ckpt.get("metadata", {}))
    metadata["exported"] = datetime.datetime.now().isoformat(timespec="seconds")
    metadata["exported_from"] = str(checkpoint)
    if made_by:
        metadata["made_by"] = made_by
    path = save_checkpoint(Path(output), model, metadata)
    logger.info(
        f"Exported {checkpoint} (step {metadata.get('step', '?')}) to {path}: keep_score "
        f"{model.conf['keep_score']}, keep_threshold {model.conf['keep_threshold']}."
    )
    return path


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.training.export", __doc__)
    parser.add_argument("--checkpoint", type=Path, required=True, help="training checkpoint (training.train)")
    parser.add_argument("--output", type=Path, required=True, help="the weights file to write")
    parser.add_argument("--keep_score", choices=KEEP_SCORES, help="keep rule's score (default: the checkpoint's)")
    parser.add_argument("--keep_threshold", type=float, help="keep rule's threshold (default: the checkpoint's)")
    parser.add_argument("--made_by", help="the commands that made the checkpoint, kept in its metadata")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.training.export` with these arguments."""
    args = parser().parse_args(argv)
    main(args.checkpoint, args.output, args.keep_score, args.keep_threshold, args.made_by)


if __name__ == "__main__":
    sys.exit(cli())
