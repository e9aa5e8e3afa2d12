"""SIFT features (pycolmap, RootSIFT) written into features.h5 in HLoc's layout.

Keypoints follow HLoc's convention: pixels of the original image with pixel centers at
integer coordinates. pycolmap returns COLMAP's convention (origin at the corner of the
first pixel), so 0.5 is subtracted here; HLoc adds it back when it imports keypoints into
a COLMAP database. (HLoc's own "dog" extractor omits this shift: its keypoints are
0.5 px off its stated convention; ours are not.)
"""

from __future__ import annotations

import argparse
import pprint
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from . import logger
from .atomic import atomic_path
from .cli import entry_point, make_parser
from .io import H5Appender, features_for_writing
from .nearest_neighbor import sift_to_rootsift

confs = {
    # HLoc's "sift": pycolmap SIFT (at most pycolmap's default 8192 features), RootSIFT,
    # grayscale, images larger than 1600 px downscaled.
    "sift": {
        "output": "feats-sift",
        "model": {
            "name": "dog",
            "options": {"first_octave": 0, "peak_threshold": 0.01},
            "descriptor": "rootsift",
            "max_keypoints": -1,
        },
        "preprocessing": {"grayscale": True, "resize_max": 1600},
    },
    # The paper's protocol: up to 4096 SIFT keypoints per image. COLMAP's default peak
    # threshold (0.02 / 3) instead of HLoc's 0.01, so that a 1-2 MP image reaches 4096
    # (HLoc's gives ~3200 on Strecha's 1536x1024) at the same cost; COLMAP keeps the
    # larger-scale features when it must drop some.
    "sift-4096": {
        "output": "feats-sift-n4096",
        "model": {
            "name": "dog",
            "options": {"first_octave": 0, "peak_threshold": 0.02 / 3},
            "descriptor": "rootsift",
            "max_keypoints": 4096,
        },
        "preprocessing": {"grayscale": True, "resize_max": 1600},
    },
    # OpenCV's binary detectors (extract_opencv): packed uint8 descriptors (32 bytes for
    # ORB, 61 for AKAZE's MLDB), matched by Hamming distance (mgnet_hloc.nearest_neighbor);
    # at most 4000 keypoints, as the paper's SIFT (Table 3's generalization test).
    "orb-4000": {
        "output": "feats-orb-n4000",
        "model": {"name": "orb", "max_keypoints": 4000, "options": {"scaleFactor": 1.2, "nlevels": 8}},
        "preprocessing": {"grayscale": True, "resize_max": 1600},
    },
    "akaze-4000": {
        "output": "feats-akaze-n4000",
        "model": {"name": "akaze", "max_keypoints": 4000, "options": {"threshold": 0.0005}},
        "preprocessing": {"grayscale": True, "resize_max": 1600},
    },
}
OPENCV_DETECTORS = ("orb", "akaze")
# what an extraction conf may hold (check_conf): the keys each extractor reads
CONF_KEYS = ("output", "model", "preprocessing")
MODEL_KEYS = {
    "dog": ("name", "options", "descriptor", "max_keypoints"),
    **dict.fromkeys(OPENCV_DETECTORS, ("name", "max_keypoints", "options")),
}
PREPROCESSING_KEYS = ("grayscale", "resize_max", "resize_force")

CHUNK_IMAGES = 32  # at most this many images per task on a Dask cluster
IMAGE_GLOBS = ["*.jpg", "*.png", "*.jpeg", "*.JPG", "*.PNG"]
_extractors: dict[tuple, object] = {}


def _sift_extractor(model_conf: dict):
    """One pycolmap SIFT per option set (created on first use; GPU where pycolmap has CUDA)."""
    options = dict(model_conf.get("options", {}))
    if model_conf.get("max_keypoints", -1) > 0:
        options["max_num_features"] = int(model_conf["max_keypoints"])
    if model_conf.get("descriptor", "rootsift") == "rootsift":
        options["normalization"] = pycolmap.Normalization.L1_ROOT
    elif model_conf["descriptor"] == "sift":
        options["normalization"] = pycolmap.Normalization.L2
    else:
        raise ValueError(f"Unknown SIFT descriptor {model_conf['descriptor']!r}.")
    key = tuple(sorted((k, str(v)) for k, v in options.items()))
    if key not in _extractors:
        device = pycolmap.Device.cuda if pycolmap.has_cuda else pycolmap.Device.cpu
        with warnings.catch_warnings():  # pycolmap 4 deprecates Sift; HLoc still uses it
            warnings.simplefilter("ignore", DeprecationWarning)
            _extractors[key] = pycolmap.Sift(
                options=pycolmap.FeatureExtractionOptions(sift=pycolmap.SiftExtractionOptions(options)),
                device=device,
            )
    return _extractors[key]


def preprocess(image: np.ndarray, preprocessing: dict) -> tuple[np.ndarray, np.ndarray]:
    """uint8 image -> (float32 grayscale in [0, 1], possibly resized; per-axis scale
    original / resized), as HLoc's ImageDataset (cv2 area interpolation)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    image = image.astype(np.float32)
    size = np.array(image.shape[:2][::-1])
    size_new = resized_size(size, preprocessing)
    if tuple(size_new) != tuple(size):
        interp = cv2.INTER_AREA if size_new.max() < size.max() else cv2.INTER_LINEAR
        image = cv2.resize(image, tuple(int(x) for x in size_new), interpolation=interp)
    scales = (size / size_new).astype(np.float32)
    return np.ascontiguousarray(image / 255.0, dtype=np.float32), scales


def resized_size(size: np.ndarray, preprocessing: dict) -> np.ndarray:
    """(w, h) after HLoc's resizing rule: the longer side to resize_max if larger
    (or always with resize_force)."""
    size = np.asarray(size)
    resize_max = preprocessing.get("resize_max")
    if resize_max and (preprocessing.get("resize_force", False) or size.max() > resize_max):
        scale = resize_max / size.max()
        return np.array([int(round(x * scale)) for x in size])
    return size


def extract_sift(image: np.ndarray, conf: dict) -> dict[str, np.ndarray]:
    """SIFT of one uint8 image ((H, W) grayscale or (H, W, 3) RGB) with an extraction conf.

    Returns float32 `keypoints` (N, 2) in original-image pixels (centers at integers),
    `descriptors` (128, N), `scores` (N,) (zeros: pycolmap gives none, as in HLoc),
    `scales` (N,), `oris` (N,) degrees, and `image_size` (2,) = (w, h).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"Expected a uint8 (H, W) or (H, W, 3) image, got {image.dtype} {image.shape}.")
    model_conf = conf["model"]
    gray, scales = preprocess(image, conf.get("preprocessing", {}))
    kpts, desc = _sift_extractor(model_conf).extract(gray)
    max_kpts = model_conf.get("max_keypoints", -1)
    if max_kpts > 0:  # pycolmap may keep a few extra orientations of the last keypoints
        kpts, desc = kpts[:max_kpts], desc[:max_kpts]
    if model_conf.get("descriptor", "rootsift") == "rootsift":
        desc = sift_to_rootsift(desc)  # pycolmap's normalization is not exact
    # COLMAP's corner-origin coordinates c in the resized image -> HLoc's convention
    # in the original image: ((c - 0.5) + 0.5) * scale - 0.5.
    xy = kpts[:, :2] * scales[None] - 0.5
    return {
        "keypoints": xy.astype(np.float32),
        "descriptors": np.ascontiguousarray(desc.T, dtype=np.float32),
        "scores": np.zeros(len(xy), np.float32),
        "scales": (kpts[:, 2] * scales.mean()).astype(np.float32),
        "oris": np.rad2deg(kpts[:, 3]).astype(np.float32),
        "image_size": np.array(image.shape[:2][::-1]),
    }


def _opencv_detector(model_conf: dict):
    """OpenCV's ORB or AKAZE with the conf's options."""
    options = dict(model_conf.get("options", {}))
    if model_conf["name"] == "orb":
        return cv2.ORB_create(nfeatures=int(model_conf.get("max_keypoints", 4000)), **options)
    if model_conf["name"] == "akaze":  # OpenCV 5 moved AKAZE to opencv_contrib's xfeatures2d
        create = getattr(cv2, "AKAZE_create", None) or getattr(getattr(cv2, "xfeatures2d", None), "AKAZE_create", None)
        if create is None:
            raise ValueError(f"AKAZE needs OpenCV's contrib modules (cv2 {cv2.__version__} lacks them).")
        return create(**options)
    raise ValueError(f"Unknown OpenCV detector {model_conf['name']!r}; known: {list(OPENCV_DETECTORS)}.")


def extract_opencv(image: np.ndarray, conf: dict) -> dict[str, np.ndarray]:
    """ORB or AKAZE (conf["model"]["name"]) of one uint8 image, in extract_sift's layout:
    keypoints (N, 2) in original-image pixels (OpenCV's centers are at integers, HLoc's
    convention), descriptors (D, N) uint8 packed bits, scores (N,) the detector's response,
    scales (N,) half OpenCV's keypoint size (its diameter; SIFT's scale is half its size in
    OpenCV's terms), oris (N,) OpenCV's angle in degrees (from x towards y in image
    coordinates, as SIFT's oris), image_size (2,) = (w, h). The max_keypoints strongest."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"Expected a uint8 (H, W) or (H, W, 3) image, got {image.dtype} {image.shape}.")
    model_conf = conf["model"]
    gray, scales = preprocess(image, conf.get("preprocessing", {}))
    keypoints, desc = _opencv_detector(model_conf).detectAndCompute((gray * 255).round().astype(np.uint8), None)
    desc = np.zeros((0, 32 if model_conf["name"] == "orb" else 61), np.uint8) if desc is None else desc
    order = np.argsort([-k.response for k in keypoints], kind="stable")
    if model_conf.get("max_keypoints", -1) > 0:
        order = order[: model_conf["max_keypoints"]]
    keypoints, desc = [keypoints[i] for i in order], desc[order]
    xy = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2)
    # resized pixel centers at integers -> original ones: (c + 0.5) * scale - 0.5
    xy = (xy + 0.5) * scales[None] - 0.5
    return {
        "keypoints": xy.astype(np.float32),
        "descriptors": np.ascontiguousarray(desc.T, dtype=np.uint8),
        "scores": np.array([k.response for k in keypoints], np.float32),
        "scales": (np.array([k.size for k in keypoints], np.float32) / 2 * scales.mean()).astype(np.float32),
        "oris": np.array([k.angle for k in keypoints], np.float32),
        "image_size": np.array(image.shape[:2][::-1]),
    }


def check_conf(conf: dict) -> dict:
    """conf, or ValueError naming what it holds that no extractor reads (a misspelt option) or
    an unknown detector: checked before any image is read, also where none is left to extract."""
    model = conf.get("model", {})
    if model.get("name") not in MODEL_KEYS:
        raise ValueError(f"Unknown extractor {model.get('name')!r}; known: {list(MODEL_KEYS)}.")
    if model.get("descriptor", "rootsift") not in ("rootsift", "sift"):
        raise ValueError(f"Unknown SIFT descriptor {model['descriptor']!r}; known: ['rootsift', 'sift'].")
    for what, given, known in (
        ("extraction conf", conf, CONF_KEYS),
        (f"{model['name']} extractor", model, MODEL_KEYS[model["name"]]),
        ("preprocessing", conf.get("preprocessing", {}), PREPROCESSING_KEYS),
    ):
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ValueError(f"Unknown {what} options {unknown}; known: {sorted(known)}.")
    return conf


def extract(image: np.ndarray, conf: dict) -> dict[str, np.ndarray]:
    """The features of one image with an extraction conf: SIFT (extract_sift) or OpenCV's
    binary detectors (extract_opencv)."""
    if conf["model"]["name"] in OPENCV_DETECTORS:
        return extract_opencv(image, conf)
    return extract_sift(image, conf)


def read_image(path: Path) -> np.ndarray:
    """Grayscale uint8 image (EXIF orientation ignored, as HLoc); ValueError naming it."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise ValueError(f"Cannot read image {path}.")
    return image


def write_image(path: Path, image: np.ndarray, jpeg_quality: int = 92) -> None:
    """An RGB uint8 image written atomically in the format of the path's extension (JPEG at
    jpeg_quality); OSError naming the path where it cannot be written."""
    with atomic_path(path, keep_extension=True) as tmp:
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
        if not cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params):
            raise OSError(f"cannot write {path}")


def check_image_dir(image_dir: Path) -> Path:
    """image_dir as a Path; FileNotFoundError / NotADirectoryError naming it otherwise."""
    image_dir = Path(image_dir)
    if not image_dir.exists():
        raise FileNotFoundError(f"Image folder {image_dir} does not exist.")
    if not image_dir.is_dir():
        raise NotADirectoryError(f"Image folder {image_dir} is not a folder.")
    return image_dir


def list_images(image_dir: Path, image_list=None) -> list[str]:
    """Image names relative to image_dir (a folder, never a pattern): all images found
    (HLoc's globs, recursively) or those of image_list (a text file of names, or a list)."""
    if image_list is None:
        image_dir = check_image_dir(image_dir)
        paths = set()
        for pattern in IMAGE_GLOBS:  # rglob: characters such as [ ] in image_dir are literal
            paths.update(p for p in image_dir.rglob(pattern) if p.is_file())
        if not paths:
            raise ValueError(f"Image folder {image_dir} holds no image ({', '.join(IMAGE_GLOBS)}, in any subfolder).")
        return sorted(p.relative_to(image_dir).as_posix() for p in paths)
    if isinstance(image_list, (str, Path)):
        with open(image_list) as f:
            names = [line.split()[0] for line in f if line.strip() and not line.startswith("#")]
        if not names:
            raise ValueError(f"Image list {image_list} is empty.")
        return names
    return [n.as_posix() if isinstance(n, Path) else str(n) for n in image_list]


class _ImageDataset(torch.utils.data.Dataset):
    """Reads images in a background worker; a failure is returned, not raised."""

    def __init__(self, image_dir: Path, names: list[str]):
        self.image_dir, self.names = Path(image_dir), names

    def __len__(self):
        return len(self.names)

    def __getitem__(self, idx):
        name = self.names[idx]
        try:
            return name, read_image(self.image_dir / name), None
        except Exception as error:  # reported by name in main, the run goes on
            return name, None, f"{type(error).__name__}: {error}"


def features_for_file(image: np.ndarray, conf: dict, as_half: bool = True) -> tuple[dict, dict]:
    """(datasets, attrs) of an image's features as features.h5 stores them, with HLoc's
    keypoint uncertainty (1 px of detection noise, in original pixels)."""
    feats = extract(image, conf)
    size = feats["image_size"]
    uncertainty = float(np.mean(size / resized_size(size, conf["preprocessing"])))
    return features_for_writing(feats, as_half, uncertainty)


def extract_chunk(
    conf: dict, image_dir: Path, names: list[str], feature_path: Path, as_half: bool = True
) -> list[tuple[str, str]]:
    """A Dask worker's task: the features of `names` as one part file of `feature_path`
    (merged by the process that owns the run); returns the (name, error) of the failures."""
    failed = []
    with H5Appender(feature_path, flush_items=len(names) + 1, flush_seconds=float("inf"), merge=False) as out:
        for name in names:
            try:
                datasets, attrs = features_for_file(read_image(Path(image_dir) / name), conf, as_half)
            except Exception as error:  # reported by name by the owner, the run goes on
                failed.append((name, f"{type(error).__name__}: {error}"))
                continue
            out.add(name, datasets, attrs)
    return failed


def _extract_all(
    conf: dict, image_dir: Path, names: list[str], out: H5Appender, as_half: bool
) -> list[tuple[str, str]]:
    """Features of `names` into `out` in this process (images read in a background
    worker); returns the (name, error) of the failures."""
    loader = torch.utils.data.DataLoader(_ImageDataset(image_dir, names), batch_size=None, num_workers=1)
    failed = []
    for name, image, error in tqdm(loader, total=len(names)):
        if error is None:
            try:
                datasets, attrs = features_for_file(image, conf, as_half)
            except Exception as extract_error:
                error = f"{type(extract_error).__name__}: {extract_error}"
        if error is not None:
            failed.append((name, error))
            continue
        out.add(name, datasets, attrs)
    return failed


def main(
    conf: dict,
    image_dir: Path,
    export_dir: Path | None = None,
    image_list: Path | list[str] | None = None,
    feature_path: Path | None = None,
    overwrite: bool = False,
    as_half: bool = True,
    scheduler=None,
) -> Path:
    """Extract features of the images in image_dir into `feature_path` (default
    export_dir / conf["output"].h5); images already there are skipped unless overwrite.
    An unreadable image is logged by name and skipped; the others are written. A folder
    without a readable image (none read, none in the file before) is a ValueError naming it.
    scheduler: chunks of CHUNK_IMAGES images on a Dask cluster (mgnet_hloc.distributed.client:
    an address, "local:N" or a Client), each worker on its own device; the same file."""
    check_conf(conf)
    image_dir = check_image_dir(image_dir)
    if feature_path is None:
        if export_dir is None:
            raise ValueError("Provide export_dir or feature_path.")
        feature_path = Path(export_dir, conf["output"] + ".h5")
    feature_path = Path(feature_path)
    names = list_images(image_dir, image_list)
    logger.info(f"Extracting local features with configuration:\n{pprint.pformat(conf)}")
    with H5Appender(feature_path, flush_items=64) as out:
        if not overwrite:
            done = out.keys()
            names = [n for n in names if n not in done]
        if not names:
            logger.info("Skipping the extraction: all images are in %s.", feature_path)
            return feature_path
        if scheduler is not None:
            from . import distributed

            with distributed.client(scheduler) as client:
                size = distributed.chunk_size(client, len(names), CHUNK_IMAGES)
                tasks = [(conf, image_dir, chunk, feature_path, as_half) for chunk in distributed.chunks(names, size)]
                errors = sorted(
                    e for r in distributed.run_tasks(client, extract_chunk, tasks, "image chunks") for e in r
                )
        else:
            errors = _extract_all(conf, image_dir, names, out, as_half)
        for name, error in errors:
            logger.error(f"Image {name}: {error}")
        failed = [name for name, _ in errors]
    logger.info(
        f"Extracted features of {len(names) - len(failed)} images into {feature_path}"
        + (
            f"; {len(failed)} failed: {', '.join(failed[:10])}" + (" ..." if len(failed) > 10 else "")
            if failed
            else "."
        )
    )
    if failed and len(failed) == len(names) and not feature_path.exists():  # nothing to match, say so
        raise ValueError(f"Image folder {image_dir} holds no readable image: all {len(failed)} failed.")
    return feature_path


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.extract_features", __doc__)
    parser.add_argument("--image_dir", type=Path, required=True, help="the folder the image names start at")
    parser.add_argument("--export_dir", type=Path, help="output folder (of EXPORT_DIR/<conf's output>.h5)")
    parser.add_argument("--conf", default="sift-4096", choices=list(confs), help="extraction conf")
    parser.add_argument("--image_list", type=Path, help="file of image names, one a line (default: all images)")
    parser.add_argument("--feature_path", type=Path, help="the features file (default: in --export_dir)")
    parser.add_argument("--overwrite", action="store_true", help="extract images already in the file again")
    parser.add_argument(
        "--scheduler",
        help="a Dask scheduler's address (tcp://host:8786) or local:N "
        "(N local worker processes): chunks of images go to its workers",
    )
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.extract_features` with these arguments."""
    args = parser().parse_args(argv)
    if args.export_dir is None and args.feature_path is None:
        raise ValueError("give --export_dir or --feature_path: where to write the features")
    main(
        confs[args.conf],
        args.image_dir,
        args.export_dir,
        args.image_list,
        args.feature_path,
        args.overwrite,
        scheduler=args.scheduler,
    )


if __name__ == "__main__":
    sys.exit(cli())
