"""Stand-in for `hloc.extract_features`, its "sift" conf only: HLoc's "dog" extractor
(pycolmap SIFT, RootSIFT, peak threshold 0.01, no keypoint limit) on grayscale images
larger than resize_max downscaled, written where and as HLoc writes them."""

import glob
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap

from . import logger

confs = {
    "sift": {
        "output": "feats-sift",
        "model": {"name": "dog"},
        "preprocessing": {"grayscale": True, "resize_max": 1600},
    },
}
GLOBS = ["*.jpg", "*.png", "*.jpeg", "*.JPG", "*.PNG"]
EPS = 1e-6


def _sift():
    options = pycolmap.SiftExtractionOptions(first_octave=0, peak_threshold=0.01)
    options.normalization = pycolmap.Normalization.L1_ROOT
    if hasattr(pycolmap, "FeatureExtractionOptions"):  # pycolmap >= 3.13
        options = pycolmap.FeatureExtractionOptions(sift=options)
    return pycolmap.Sift(options=options, device=pycolmap.Device.cpu)


def _rootsift(desc):
    desc = desc / (np.linalg.norm(desc, ord=1, axis=-1, keepdims=True) + EPS)
    desc = np.sqrt(desc.clip(min=EPS))
    return desc / (np.linalg.norm(desc, axis=-1, keepdims=True) + EPS)


def main(conf, image_dir, export_dir=None, as_half=True, image_list=None, feature_path=None, overwrite=False):
    """Features of every image under image_dir (names relative to it) into feature_path
    (default export_dir / conf["output"].h5); images already there are skipped. Returns the path."""
    if conf["model"]["name"] != "dog":
        raise NotImplementedError("this stand-in extracts SIFT (model 'dog') only")
    image_dir = Path(image_dir)
    if image_list is None:
        paths = sorted({p for g in GLOBS for p in glob.glob((image_dir / "**" / g).as_posix(), recursive=True)})
        names = [Path(p).relative_to(image_dir).as_posix() for p in paths]
    else:
        names = list(image_list)
    if feature_path is None:
        feature_path = Path(export_dir, conf["output"] + ".h5")
    feature_path = Path(feature_path)
    feature_path.parent.mkdir(exist_ok=True, parents=True)
    if feature_path.exists() and not overwrite:
        with h5py.File(str(feature_path), "r") as fd:
            done = set()
            fd.visititems(lambda k, o: done.add(k) if isinstance(o, h5py.Group) and "keypoints" in o else None)
        names = [n for n in names if n not in done]
    if not names:
        logger.info("Skipping the extraction.")
        return feature_path
    sift = _sift()
    resize_max = conf["preprocessing"].get("resize_max")
    for name in names:
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        size = np.array(image.shape[:2][::-1])
        if resize_max and max(size) > resize_max:
            new = tuple(int(round(x * resize_max / max(size))) for x in size)
            image = cv2.resize(image, new, interpolation=cv2.INTER_AREA)
        keypoints, descriptors = sift.extract(image / 255.0)
        scale = (size / np.array(image.shape[:2][::-1])).astype(np.float32)
        pred = {
            "keypoints": (keypoints[:, :2] + 0.5) * scale[None] - 0.5,
            "scales": keypoints[:, 2] * scale.mean(),
            "oris": np.rad2deg(keypoints[:, 3]),
            "scores": np.zeros(len(keypoints), np.float32),
            "descriptors": _rootsift(descriptors).T,
            "image_size": size,
        }
        if as_half:
            pred = {k: v.astype(np.float16) if v.dtype == np.float32 else v for k, v in pred.items()}
        with h5py.File(str(feature_path), "a") as fd:
            if name in fd:
                del fd[name]
            grp = fd.create_group(name)
            for k, v in pred.items():
                grp.create_dataset(k, data=v)
    logger.info("Finished exporting features.")
    return feature_path
