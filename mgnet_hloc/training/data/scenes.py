"""Posed image collections: Strecha-format scenes and COLMAP models with their images.

A scene is a list of `View`s with world-to-camera poses (x_cam = R X + t) and pinhole
intrinsics in HLoc's pixel convention (pixel centers at integer coordinates).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ...geometry import normalize_keypoints, relative_pose
from ...poses import rotation_angle_deg

STRECHA_SPLIT = {
    "train": ("Herz-Jesus-P25", "Herz-Jesus-P8", "entry-P10"),
    "validation": ("fountain-P11",),
}


@dataclass
class View:
    """One posed image. `normalize` maps (N, 2) pixels to normalized camera coordinates
    (K^-1 by default; a COLMAP camera's own model where it has distortion)."""

    name: str
    image_path: Path
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]  # (w, h)
    normalize: Optional[Callable[[np.ndarray], np.ndarray]] = field(default=None, repr=False)

    def normalized(self, kpts: np.ndarray) -> np.ndarray:
        if self.normalize is not None:
            return self.normalize(kpts)
        return normalize_keypoints(kpts, self.K)


def read_strecha_camera(path: Path, image_size: Optional[tuple[int, int]] = None):
    """Parse a Strecha .camera file: returns (K, R, t, size), R, t world-to-camera.

    The file holds K for its own image size (line 9), the camera-to-world rotation and the
    camera CENTER. For images of another size (e.g. a copy halved to 1536x1024), K
    is scaled to `image_size` with the pixel-center convention u' = (u + 0.5) s - 0.5.
    """
    path = Path(path)
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        values = np.array([float(v) for row in rows[:9] for v in row])
        if len(rows) < 9 or len(values) != 9 + 3 + 9 + 3 + 2:
            raise ValueError(f"expected 9 lines with 3+3+3+3+3+3+3+3+2 numbers, got {len(values)} numbers")
    except (OSError, ValueError) as error:
        raise ValueError(f"Cannot parse Strecha camera file {path}: {error}") from None
    K = values[:9].reshape(3, 3)
    R_c2w = values[12:21].reshape(3, 3)
    center = values[21:24]
    size = (int(values[24]), int(values[25]))
    if abs(np.linalg.det(R_c2w) - 1) > 1e-3:
        raise ValueError(f"Strecha camera file {path}: lines 5-7 are not a rotation")
    if image_size is not None and tuple(image_size) != size:
        sx, sy = image_size[0] / size[0], image_size[1] / size[1]
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise ValueError(f"{path}: image size {tuple(image_size)} is not a uniform scaling of the camera's {size}")
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
        K = S @ K
        size = tuple(int(v) for v in image_size)
    R = R_c2w.T
    return K, R, -R @ center, size


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise ValueError(f"Cannot read image {path}")
    return image.shape[1], image.shape[0]


def load_strecha_scene(scene_dir: Path) -> list[View]:
    """Views of a Strecha scene: SCENE/images/*.jpg with SCENE/gt_dense_cameras/*.camera."""
    scene_dir = Path(scene_dir)
    image_dir, camera_dir = scene_dir / "images", scene_dir / "gt_dense_cameras"
    if not image_dir.is_dir() or not camera_dir.is_dir():
        raise FileNotFoundError(f"{scene_dir} is not a Strecha scene (needs images/ and gt_dense_cameras/)")
    views = []
    for image_path in sorted(image_dir.iterdir()):
        if image_path.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        camera_path = camera_dir / (image_path.name + ".camera")
        if not camera_path.exists():
            raise FileNotFoundError(f"No ground-truth camera {camera_path} for image {image_path}")
        K, R, t, size = read_strecha_camera(camera_path, _image_size(image_path))
        views.append(View(image_path.name, image_path, K, R, t, size))
    if len(views) < 2:
        raise ValueError(f"Strecha scene {scene_dir} has fewer than 2 images")
    return views


def load_colmap_scene(model_dir: Path, image_dir: Path) -> tuple[list[View], dict]:
    """Registered views of a COLMAP model and, per pair of view indices, the number of 3D
    points they share (None when the model has no points: pairs are then chosen by pose
    and by their ground-truth inliers). Keypoints are normalized through the camera's own model
    (distortion included); K is its pinhole part, shifted to HLoc's pixel convention."""
    import pycolmap

    model_dir, image_dir = Path(model_dir), Path(image_dir)
    if not model_dir.exists():
        raise FileNotFoundError(f"COLMAP model not found: {model_dir}")
    reconstruction = pycolmap.Reconstruction(str(model_dir))
    views, point_sets = [], []
    for image_id in sorted(reconstruction.images):
        image = reconstruction.images[image_id]
        if not image.has_pose:
            continue
        camera = reconstruction.cameras[image.camera_id]
        path = image_dir / image.name
        if not path.exists():
            raise FileNotFoundError(f"Image {image.name} of model {model_dir} not found in {image_dir}")
        K = np.array(camera.calibration_matrix(), np.float64)
        K[:2, 2] -= 0.5  # COLMAP's corner origin -> pixel centers at integers
        pose = image.cam_from_world()

        def normalize(kpts, camera=camera):
            return np.asarray(camera.cam_from_img(np.asarray(kpts, np.float64) + 0.5), np.float64)

        views.append(
            View(
                image.name,
                path,
                K,
                pose.rotation.matrix(),
                np.asarray(pose.translation),
                (camera.width, camera.height),
                normalize,
            )
        )
        point_sets.append({p.point3D_id for p in image.points2D if p.has_point3D()})
    if not reconstruction.num_points3D():
        return views, None
    covisible = {(i, j): len(point_sets[i] & point_sets[j]) for i, j in itertools.combinations(range(len(views)), 2)}
    return views, covisible


def select_pairs(
    views: list[View], max_rotation_deg: float = 60.0, covisible: Optional[dict] = None, min_covisible: int = 0
) -> list[tuple[int, int]]:
    """Index pairs (i < j) whose relative rotation is at most max_rotation_deg (and that
    share at least min_covisible 3D points, when covisibility is known)."""
    pairs = []
    for i, j in itertools.combinations(range(len(views)), 2):
        R, _ = relative_pose(views[i].R, views[i].t, views[j].R, views[j].t)
        if rotation_angle_deg(R, np.eye(3)) > max_rotation_deg:
            continue
        if covisible is not None and covisible.get((i, j), 0) < min_covisible:
            continue
        pairs.append((i, j))
    return pairs


def without_views(
    views: list[View], covisible: Optional[dict], exclude, source: str
) -> tuple[list[View], Optional[dict]]:
    """The views whose names are not in `exclude` and their covisibility counts re-indexed
    (None stays None); an excluded name that is not a view is an error naming `source`."""
    exclude = set(exclude)
    unknown = exclude - {v.name for v in views}
    if unknown:
        raise ValueError(f"{source}: excluded images {sorted(unknown)} are not in the scene")
    ids = [k for k, v in enumerate(views) if v.name not in exclude]
    if covisible is not None:
        covisible = {(a, b): covisible[(ids[a], ids[b])] for a, b in itertools.combinations(range(len(ids)), 2)}
    return [views[k] for k in ids], covisible
