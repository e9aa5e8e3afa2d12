"""Stand-in for `hloc.match_features`: HLoc's main() (where the matches file lands, which
pairs are matched) and its per-pair data, with the matcher found by dynamic_load."""

from pathlib import Path

import h5py
import torch

from . import logger, matchers
from .utils.base_model import dynamic_load
from .utils.parsers import names_to_pair, names_to_pair_old, parse_retrieval


def main(conf, pairs, features, export_dir=None, matches=None, features_ref=None, overwrite=False):
    """Match the pairs of the file `pairs`; return the matches file. `features` is a file
    path (then `matches` is required) or a name in export_dir (then the matches default to
    export_dir / f"{features}_{conf['output']}_{pairs.stem}.h5")."""
    if isinstance(features, Path) or Path(features).exists():
        features_q = features
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
    else:
        if export_dir is None:
            raise ValueError(f"Provide an export_dir if features is not a file path: {features}.")
        features_q = Path(export_dir, features + ".h5")
        if matches is None:
            matches = Path(export_dir, f"{features}_{conf['output']}_{pairs.stem}.h5")
    if features_ref is None:
        features_ref = features_q
    match_from_paths(conf, Path(pairs), Path(matches), Path(features_q), Path(features_ref), overwrite)
    return matches


def _new_pairs(pairs_all, match_path):
    """(a, b) and (b, a) once; pairs already in the matches file (any key form) skipped."""
    pairs = []
    for i, j in pairs_all:
        if (i, j) not in pairs and (j, i) not in pairs:
            pairs.append((i, j))
    if match_path is None or not match_path.exists():
        return pairs
    with h5py.File(str(match_path), "r") as fd:
        keys = (names_to_pair, names_to_pair_old)
        return [(i, j) for i, j in pairs if not any(k(a, b) in fd for k in keys for a, b in ((i, j), (j, i)))]


def _image_data(fd, name, suffix):
    """Every dataset of the image's group as a float tensor with a batch axis, and an empty
    image of its size (only its size is used)."""
    grp = fd[name]
    data = {k + suffix: torch.from_numpy(v[()]).float()[None] for k, v in grp.items()}
    data["image" + suffix] = torch.empty((1, 1) + tuple(int(s) for s in grp["image_size"][()])[::-1])
    return data


@torch.no_grad()
def match_from_paths(conf, pairs_path, match_path, feature_path_q, feature_path_ref, overwrite=False):
    logger.info(f"Matching local features with configuration:\n{conf}")
    if not feature_path_q.exists():
        raise FileNotFoundError(f"Query feature file {feature_path_q}.")
    if not feature_path_ref.exists():
        raise FileNotFoundError(f"Reference feature file {feature_path_ref}.")
    match_path.parent.mkdir(exist_ok=True, parents=True)
    assert pairs_path.exists(), pairs_path
    pairs = [(q, r) for q, rs in parse_retrieval(pairs_path).items() for r in rs]
    pairs = _new_pairs(pairs, None if overwrite else match_path)
    if not pairs:
        logger.info("Skipping the matching.")
        return
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = dynamic_load(matchers, conf["model"]["name"])(conf["model"]).eval().to(device)
    for name0, name1 in pairs:
        with h5py.File(str(feature_path_q), "r") as fq, h5py.File(str(feature_path_ref), "r") as fr:
            data = {**_image_data(fq, name0, "0"), **_image_data(fr, name1, "1")}
        data = {k: v if k.startswith("image") else v.to(device) for k, v in data.items()}
        pred = model(data)
        with h5py.File(str(match_path), "a") as fd:
            pair = names_to_pair(name0, name1)
            if pair in fd:
                del fd[pair]
            grp = fd.create_group(pair)
            grp.create_dataset("matches0", data=pred["matches0"][0].cpu().short().numpy())
            if "matching_scores0" in pred:
                grp.create_dataset("matching_scores0", data=pred["matching_scores0"][0].cpu().half().numpy())
    logger.info("Finished exporting matches.")
